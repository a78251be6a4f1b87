"""Where the session's time goes, per stage, per pacing period (the bench's figures).

Every part of the loop adds the wall time it spent to its stage (:data:`STAGES`):

- ``team``: the robot team's interface — observe, apply the torques, step (for MuJoCo: the
  physics);
- ``law``: the control law — the reference integrator, the feed-forwards, (7)–(25), and the
  session's control-period bookkeeping (first-order hold, preload, squeeze, clutch);
- ``mappings``: the forward (26)–(30) and backward (31)–(32) mappings, the load-free σ, the
  rendering of each thimble's command;
- ``thimble_io``: reading the thimbles' States and sending their commands;
- ``operator``: reading the operator source and its watchdog;
- ``recording``: handing messages to the recorder (and the scene's poses);
- ``live_view``: the live view's share of the recording calls (``--view``);
- ``other``: the rest of the loop (pacing arithmetic, progress, the loop itself; sleep is not
  work and is left out).

At each pacing period's end the stages' sums become one sample each; :meth:`Stages.figures`
gives, per stage, the mean time per control period [µs] and the p99 per pacing period [ms],
and the same-run ratio of everything but the team and the law to the team and the law.
"""

from __future__ import annotations

import time
from typing import Any

from host.session.histogram import DurationHistogram

__all__ = ["STAGES", "Stages"]

STAGES = ("team", "law", "mappings", "thimble_io", "operator", "recording", "live_view",
          "other")


class Stages:
    """Per-stage sums of the current pacing period, and their history (module doc)."""

    clock = staticmethod(time.perf_counter)

    def __init__(self) -> None:
        self.acc = dict.fromkeys(STAGES, 0.0)  #: the current period's sums [s]
        #: each stage's sums per pacing period, in constant memory (histogram.py)
        self.history = {k: DurationHistogram() for k in STAGES}
        self.control_periods = 0

    def add(self, stage: str, seconds: float) -> None:
        self.acc[stage] += seconds

    def period_end(self, busy_s: float, control_periods: int) -> None:
        """Close a pacing period that worked ``busy_s`` [s] over ``control_periods`` control
        periods: what no stage claimed is ``other``."""
        acc = self.acc
        acc["other"] = max(0.0, busy_s - sum(v for k, v in acc.items() if k != "other"))
        for k, v in acc.items():
            self.history[k].add(v)
            acc[k] = 0.0
        self.control_periods += control_periods

    def figures(self) -> dict[str, Any]:
        n = max(1, self.control_periods)
        per: dict[str, dict[str, float]] = {}
        total = {}
        for k, h in self.history.items():
            total[k] = h.total
            p99 = h.percentile(99) if h.count else 0.0
            per[k] = {"us_per_control_period": round(1e6 * total[k] / n, 2),
                      "p99_ms_per_pacing_period": round(1e3 * p99, 3)}
        core = total["team"] + total["law"]
        book = sum(v for k, v in total.items() if k not in ("team", "law"))
        return {"stages": per, "control_periods": self.control_periods,
                "bookkeeping_over_team_and_law": round(book / core, 3) if core > 0 else None}
