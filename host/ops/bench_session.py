"""``thimble-host bench session``: the real session, and where its time goes.

For each team size N the whole (iv) system runs as ``demo`` runs it (two emulated thimbles in
one device service over Zenoh on 127.0.0.1, the scripted operator, the MuJoCo team, the
recording in its own process), once paced to the wall clock and once flat out (no sleeping:
what the loop costs when nothing waits). For each run: the time per stage and control period
(host.session.stages: team, law, mappings, thimble I/O, operator, recording, live view,
other), the loop's duty (p50 / p99 of each pacing period's work over its length), the
real-time factor, the stalls, and the same-run ratio of everything but the team and the law
to the team and the law (``--ros2``: each run again with the session published on ROS 2, the
pair one after the other). Figures only: the machine is shared, so compare ratios of one run.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from host.experiments.iv import PickPlaceConfig, PickPlaceHooks, run_pick_and_place
from host.ros2.options import tap_factory

__all__ = ["bench_session", "machine"]


def machine() -> dict[str, Any]:
    """What the figures were measured on: Python, CPUs, the load average when asked."""
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"python": platform.python_version(), "cpus": os.cpu_count(), "loadavg": load,
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def _one(n: int, realtime: bool, duration: float | None, seed: int,
         out: Path, ros2: bool = False) -> dict[str, Any]:
    res = run_pick_and_place(PickPlaceConfig(
        n_robots=n, out_dir=out, seed=seed, realtime=realtime, figures=False,
        stem=f"n{n}_{'paced' if realtime else 'flat'}{'_ros2' if ros2 else ''}",
        session_overrides={"duration_s": duration} if duration else {}),
        PickPlaceHooks(tap=tap_factory(enabled=ros2)))
    s = res.summary
    busy = s.get("loop_busy", {})
    period = busy.get("period_ms") or 10.0
    st = s.get("stages", {})
    rec = s.get("recording", {})
    return {
        "robots": n, "paced": realtime, "ros2": ros2, "session_s": s.get("t_end_s"),
        "wall_s": s.get("wall_s"),
        "realtime_factor": s.get("realtime_factor"),
        "duty_p50": round(busy.get("p50_ms", float("nan")) / period, 3),
        "duty_p99": round(busy.get("p99_ms", float("nan")) / period, 3),
        "duty_mean": busy.get("duty"), "busy_max_ms": busy.get("max_ms"),
        "stalled_s": s.get("stalled_s"), "longest_stall_s": s.get("longest_stall_s"),
        "late_ticks": s.get("late_ticks"),
        "stages_us_per_control_period": {k: v["us_per_control_period"]
                                         for k, v in st.get("stages", {}).items()},
        "stages_p99_ms_per_pacing_period": {k: v["p99_ms_per_pacing_period"]
                                            for k, v in st.get("stages", {}).items()},
        "bookkeeping_over_team_and_law": st.get("bookkeeping_over_team_and_law"),
        "device_safe_s": s.get("device_safe_s"),
        "recording_dropped": rec.get("dropped_total"),
        "ros2_dropped": (s.get("ros2") or {}).get("dropped_total") if ros2 else None,
        "ros2_tap_s": (s.get("ros2") or {}).get("tap_s") if ros2 else None,
        "goals_met": res.metrics.get("ok"),
        "failures": res.metrics.get("failures", []),
    }


def bench_session(robots: list[int], *, paced: bool = True, flat: bool = True,
                  duration: float | None = None, seed: int = 0,
                  out_dir: Path | None = None, ros2: bool = False) -> dict[str, Any]:
    """The figures of every (N, paced / flat) run (module doc); with ``ros2`` each run is
    followed by the same run with ``--ros2`` (the session published on ROS 2 from a node in
    its own process), so the pair is measured under the same load."""
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-session-") as tmp:
        out = Path(out_dir) if out_dir is not None else Path(tmp)
        for n in robots:
            for realtime in ([True] if paced else []) + ([False] if flat else []):
                for with_ros2 in ([False, True] if ros2 else [False]):
                    runs.append(_one(n, realtime, duration, seed, out, with_ros2))
    return {"runs": runs, "machine": machine()}
