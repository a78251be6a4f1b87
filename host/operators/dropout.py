"""A fault-injecting operator source: the wrapped source's samples stop arriving for a while
(the session's operator watchdog then freezes the object reference)."""

from __future__ import annotations

from typing import Any

from host.operators.base import OperatorSample, OperatorSource, SteppedSource

__all__ = ["OperatorDropout"]



class OperatorDropout(OperatorSource):
    """Fault injection: during [start, end) of the session clock the wrapped source's samples
    stop arriving (``latest`` keeps returning the last one before the dropout, which goes
    stale). Forwards ``step``, ``feedback`` and the scripted operator's attributes."""

    def __init__(self, inner: OperatorSource, start: float, end: float) -> None:
        super().__init__()
        if not end > start:
            raise ValueError(f"dropout [{start}, {end}): allowed end > start [s]")
        self.inner, self.start_t, self.end_t = inner, float(start), float(end)
        self._held: OperatorSample | None = None
        self._cur: OperatorSample | None = None
        self._now = 0.0

    def describe(self) -> str:
        return f"{self.inner.describe()} with a dropout in [{self.start_t:g}, {self.end_t:g}) s"

    def _start(self) -> None:
        self.inner.start()

    def _close(self) -> None:
        self.inner.close()

    def step(self, t: float) -> OperatorSample | None:
        self._now = t
        if isinstance(self.inner, SteppedSource):
            self._cur = self.inner.step(t)
        else:
            self._cur = self.inner.latest()
        return self.latest()

    def latest(self) -> OperatorSample | None:
        s = self._cur
        if self.start_t <= self._now < self.end_t:
            return self._held
        self._held = s
        return s

    def __getattr__(self, name: str) -> Any:  # phase, done, feedback, ...
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
