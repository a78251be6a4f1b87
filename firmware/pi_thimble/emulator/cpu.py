"""CPU time spent inside the emulator, counted once however its calls nest.

The chip emulators and the thimble's physics run in the device's own process only on this
machine (a Pi has the real chips instead): benchmarks subtract this time to give the service's
own cost. :class:`CpuMeter` wraps the emulated buses' entry points (an SPI transfer, an I2C
read or write); a call made from inside another (the physics sampled during an ADC transfer)
is part of the outer one.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

__all__ = ["CpuMeter"]


class CpuMeter:
    """Thread CPU time [s] spent inside the wrapped calls (outermost calls only)."""

    def __init__(self) -> None:
        self._cpu_s = 0.0
        self._lock = threading.Lock()
        self._inside = threading.local()

    @property
    def cpu_s(self) -> float:
        """The total so far [s] (every thread)."""
        return self._cpu_s

    def wrap(self, fn: F) -> F:
        """``fn`` with its thread CPU time added to :attr:`cpu_s`."""
        inside, lock, clock = self._inside, self._lock, time.thread_time

        def metered(*args: Any, **kw: Any) -> Any:
            if getattr(inside, "depth", 0):
                return fn(*args, **kw)
            inside.depth = 1
            c0 = clock()
            try:
                return fn(*args, **kw)
            finally:
                dt = clock() - c0
                inside.depth = 0
                with lock:
                    self._cpu_s += dt

        return metered  # type: ignore[return-value]
