"""The session's clock against the wall clock: sleep to keep real time, count what is lost.

At every pacing period (the operator period, 10 ms) :meth:`Pacer.period_end` compares session
time t with the wall clock. Ahead: it sleeps the difference. Behind by up to ``jitter_s``:
nothing (the next periods, run without sleeping, make it up). Behind by more: a stall — the
lag is not made up (the thimbles regulate in wall time, and a session catching up would show
the operator their response slowed by the catch-up factor); the pacing origin moves by it.
The figures: ``max_lag_s`` (the longest lag), ``stalled_s`` (the time not made up),
``longest_stall_s``, ``late_ticks`` (stalls above 50 ms), and ``loop_busy``: how much of each
period the loop worked (p50 / p99 / max [ms], and ``duty``, the mean share; above 1 the machine
cannot keep real time). Without ``realtime`` nothing sleeps and only the busy time is kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from host.session.histogram import DurationHistogram
from host.session.steps import busy_figures, pace

__all__ = ["Pacer", "LATE_S"]

#: a stall longer than this counts as a late tick [s]
LATE_S = 0.05


class Pacer:
    """Session time paced to the wall clock (module doc)."""

    def __init__(self, period_s: float, *, realtime: bool, jitter_s: float,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.period_s = period_s
        self.realtime = realtime
        self.jitter_s = jitter_s
        self._clock = clock
        self._sleep = sleep
        self.lag_max = 0.0
        self.stalled = 0.0
        self.longest_stall = 0.0
        self.late_ticks = 0
        self.stalls: list[tuple[float, float]] = []  # (session time, stall [s])
        #: the work of each period, sleep excluded [s], in constant memory (histogram.py)
        self.busy = DurationHistogram()
        self.wall0 = self._busy_t0 = self._pace0 = 0.0

    def start(self) -> None:
        self.wall0 = self._busy_t0 = self._pace0 = self._clock()

    def wall(self) -> float:
        """Wall time since :meth:`start` [s]."""
        return self._clock() - self.wall0

    def period_end(self, t: float) -> float:
        """The pacing decision after the period that ends at session time ``t`` [s]; returns
        the period's work [s] (sleep excluded)."""
        now = self._clock()
        busy = now - self._busy_t0
        self.busy.add(busy)
        if self.realtime:
            lag = now - self._pace0 - t
            sleep_s, stall_s = pace(lag, self.jitter_s)
            if sleep_s > 0:
                self._sleep(sleep_s)
            else:
                self.lag_max = max(self.lag_max, lag)
            if stall_s > 0:  # go on at real-time rate from here (module doc)
                self.stalled += stall_s
                self._pace0 += stall_s
                self.longest_stall = max(self.longest_stall, stall_s)
                self.stalls.append((t, stall_s))
                if stall_s > LATE_S:
                    self.late_ticks += 1
        self._busy_t0 = self._clock()
        return busy

    def figures(self) -> dict[str, Any]:
        return {"max_lag_s": round(self.lag_max, 4), "late_ticks": self.late_ticks,
                "stalled_s": round(self.stalled, 3),
                "longest_stall_s": round(self.longest_stall, 4),
                "stalls": len(self.stalls),
                "loop_busy": busy_figures(self.busy, self.period_s)}
