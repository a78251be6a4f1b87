"""What each thimble says it did, from every State it publishes, on the link's receive thread.

The session's 100 Hz thimble tick reads only the newest State, and a stalled loop reads none:
it cannot see what the devices did meanwhile (a watchdog SAFE during a stall, say). A
:class:`StateLedger` is told every State as it arrives (the link's ``on_message``, chained to
whatever was there) and keeps, by the device's own clock (``t_device``): the time spent in each
mode, with the force rendering saturated (``StateFlags.SATURATED``) and with the force cap hit,
counted over the intervals between consecutive States (each interval in the mode of the State
that opened it; an interval longer than ``max_gap_s`` — lost States — is counted up to
``max_gap_s`` only, and the rest as unknown). The first ACTIVE State starts the session's
accounting: a device still waiting for its first command is SAFE by design, not by fault.

A ledger may also hand every State to a ``sink`` (the recording), so that the recorded States
include the ones a stalled loop missed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pi_thimble.links.base import Link
from pi_thimble.protocol import Message, Mode, State, StateFlags

__all__ = ["StateLedger", "LedgerFigures"]

#: called on the receive thread with each State and its arrival time [s, host monotonic]
StateSink = Callable[[State, float], None]


@dataclass
class LedgerFigures:
    """A snapshot of one ledger [s, device clock] and counts."""

    states: int = 0  # States seen
    active_s: float = 0.0  # time ACTIVE after the first ACTIVE State
    safe_s: float = 0.0  # time SAFE after the first ACTIVE State
    fault_s: float = 0.0  # time FAULT after the first ACTIVE State
    saturated_s: float = 0.0  # time with SATURATED set (any mode) after the first ACTIVE
    force_cap_s: float = 0.0  # time with FORCE_CAP_HIT set after the first ACTIVE
    unknown_s: float = 0.0  # time in gaps longer than max_gap_s (lost States)
    safe_episodes: int = 0  # transitions into SAFE or FAULT after the first ACTIVE
    intervals: list[tuple[float, float, int]] = field(default_factory=list)  # SAFE/FAULT spans

    def as_dict(self) -> dict[str, Any]:
        return {"states": self.states, "active_s": round(self.active_s, 4),
                "safe_s": round(self.safe_s, 4), "fault_s": round(self.fault_s, 4),
                "saturated_s": round(self.saturated_s, 4),
                "force_cap_s": round(self.force_cap_s, 4),
                "unknown_s": round(self.unknown_s, 4), "safe_episodes": self.safe_episodes}


class StateLedger:
    """Mode times of one thimble from every State it publishes (module doc)."""

    def __init__(self, name: str, *, sink: StateSink | None = None,
                 max_gap_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.sink = sink
        self.max_gap_s = max_gap_s
        self._clock = clock
        self._lock = threading.Lock()
        self._fig = LedgerFigures()
        self._prev: State | None = None
        self._started = False  # the first ACTIVE State was seen
        self._safe_since: float | None = None
        self.sink_errors = 0

    def attach(self, link: Link) -> None:
        """Be told every message ``link`` accepts (after its current ``on_message``)."""
        before = getattr(link, "on_message", None)

        def on_message(msg: Message) -> None:
            if before is not None:
                before(msg)
            if isinstance(msg, State):
                self.on_state(msg)

        link.on_message = on_message

    def on_state(self, st: State, t_rx: float | None = None) -> None:
        """Account for one State (receive thread)."""
        t_rx = self._clock() if t_rx is None else t_rx
        with self._lock:
            self._account(st)
        sink = self.sink
        if sink is not None:
            try:
                sink(st, t_rx)
            except Exception:  # noqa: BLE001 - the recording counts its own losses; the
                self.sink_errors += 1  # ledger must keep accounting whatever it does

    def _account(self, st: State) -> None:
        f = self._fig
        f.states += 1
        prev, self._prev = self._prev, st
        mode = int(st.mode)
        if not self._started:
            if mode != int(Mode.ACTIVE):
                return
            self._started = True
            return
        if prev is None:
            return
        dt = float(st.t_device) - float(prev.t_device)
        if not dt > 0.0:  # a restarted device (new clock) or a duplicate: nothing to count
            return
        if dt > self.max_gap_s:
            f.unknown_s += dt - self.max_gap_s
            dt = self.max_gap_s
        pm = int(prev.mode)
        if pm == int(Mode.ACTIVE):
            f.active_s += dt
        elif pm == int(Mode.SAFE):
            f.safe_s += dt
        elif pm == int(Mode.FAULT):
            f.fault_s += dt
        flags = StateFlags(int(prev.flags))
        if StateFlags.SATURATED in flags:
            f.saturated_s += dt
        if StateFlags.FORCE_CAP_HIT in flags:
            f.force_cap_s += dt
        bad = mode in (int(Mode.SAFE), int(Mode.FAULT))
        if bad and self._safe_since is None:
            self._safe_since = float(st.t_device)
            f.safe_episodes += 1
        elif not bad and self._safe_since is not None:
            f.intervals.append((self._safe_since, float(st.t_device), pm))
            self._safe_since = None

    def figures(self) -> LedgerFigures:
        """A copy of the figures so far."""
        with self._lock:
            f = self._fig
            return LedgerFigures(f.states, f.active_s, f.safe_s, f.fault_s, f.saturated_s,
                                 f.force_cap_s, f.unknown_s, f.safe_episodes,
                                 list(f.intervals))
