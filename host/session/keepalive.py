"""Thimble commands kept alive across short stalls of the session loop.

The devices go SAFE when no valid command arrives for their watchdog time (50 ms). A short
hiccup of the host (the scheduler, a page fault) can hold the session's loop for some tens of
milliseconds, and each such hiccup would retract the platforms in the middle of a grasp.
:class:`CommandKeeper` is a small thread that re-sends each thimble's last command (same mode,
tilt, d and force set point; a new sequence number and send time) when the loop has not sent
one for ``period_s``, but only while the loop's own last command is younger than ``max_age_s``
(the session's ``keepalive_s``, 50 ms, at most twice the watchdog): a loop that hangs longer
lets the devices go SAFE within max_age + watchdog + one device period ≈ 110 ms of its last
command, and a host process that dies takes the keeper with it. Sends of the loop and of the
keeper share one lock, so sequence numbers reach each device in order.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass
class _Last:
    resend: Callable[[], object]  # sends the same command again (new seq, new t_host)
    t_loop: float  # when the loop sent it [s, monotonic]
    t_any: float  # when anyone last sent for this thimble [s, monotonic]


class CommandKeeper:
    """Re-send the last command of each thimble during short loop stalls (module doc)."""

    def __init__(self, period_s: float = 0.02, max_age_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self.max_age_s = max_age_s
        self.clock = clock
        self.lock = threading.Lock()  #: held around every send (loop and keeper)
        self.resent = 0
        self._last: dict[str, _Last] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sent(self, name: str, resend: Callable[[], object]) -> None:
        """The loop sent a command for thimble ``name`` (call with :attr:`lock` held)."""
        now = self.clock()
        self._last[name] = _Last(resend, now, now)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="command-keeper",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None

    def step(self) -> int:
        """One check (the thread calls it every period): returns how many were re-sent."""
        n = 0
        with self.lock:
            now = self.clock()
            for name, last in self._last.items():
                if now - last.t_any < self.period_s or now - last.t_loop > self.max_age_s:
                    continue
                try:
                    last.resend()
                except Exception as exc:  # noqa: BLE001 - the loop reports send errors
                    log.debug("keep-alive of %s not sent: %s", name, exc)
                    continue
                last.t_any = now
                n += 1
            self.resent += n
        return n

    def _run(self) -> None:
        while not self._stop.wait(self.period_s / 2.0):
            self.step()
