"""One client per thimble, over any link (host role).

A :class:`ThimbleClient` wraps a :class:`pi_thimble.links.base.Link` opened in the host role.
It keeps the latest :class:`~pi_thimble.protocol.State` only (the link's ``latest`` slot: no
queue, nothing ever blocks on the network thread), measures sequence gaps and message age,
and sends commands with increasing sequence numbers, the host's monotonic time and a
time-to-live (docs/architecture.md, docs/device.md).

Gap counting works by polling: between two polls the link's receive count for ``State``
grows by ``Δcount`` while the device's sequence number grows by ``Δseq``; the difference
``Δseq − Δcount`` is the number of states lost in between. That needs no callback on the
receive thread and is exact as long as states are not reordered (Zenoh, serial and CAN keep
the order of one sender).

Freshness and versions (docs/protocol.md): every command echoes the device epoch of the newest
State received (or of the last Info), so a device that restarted or drew a new epoch after an
idle spell is followed with no step of the operator's; a thimble whose frames speak another
protocol version (counted BAD_VERSION by the link) is never commanded: :meth:`command` and
:meth:`check_version` raise :class:`VersionMismatchError` with one line naming both versions and
the fix.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pi_thimble.defaults import COMMAND_TTL_S
from pi_thimble.errors import ConfigError, LinkError, RunError
from pi_thimble.links import open_link
from pi_thimble.links.base import Link
from pi_thimble.protocol import (
    PROTOCOL_VERSION,
    Command,
    CommandMode,
    Info,
    State,
    validate,
    version_mismatch_text,
)

log = logging.getLogger(__name__)

SEQ_MOD = 1 << 32  #: sequence numbers are u32 and wrap
#: a backwards jump larger than this is taken as a restart of the sender, not a late message
RESTART_JUMP = 1 << 16


class VersionMismatchError(RunError):
    """The thimble speaks another protocol version: it is not commanded (exit 1). The
    message names both versions and the fix."""


def seq_delta(new: int, old: int) -> int:
    """Signed distance from ``old`` to ``new`` on the u32 circle, in (−2³¹, 2³¹]."""
    d = (new - old) % SEQ_MOD
    return d - SEQ_MOD if d > SEQ_MOD // 2 else d


@dataclass
class SequenceTracker:
    """Counts received, lost, duplicate and late messages of one sender from their seq.

    ``update(seq)`` is fed every message (callback style); ``update_polled(seq, count)`` is
    fed the latest message and the link's running receive count (polling style). Both keep
    the same figures. A large backwards jump (> ``RESTART_JUMP``) means the sender restarted:
    the baseline moves and ``restarts`` counts it.
    """

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    late: int = 0
    restarts: int = 0
    last_seq: int | None = None
    _last_count: int | None = None

    def update(self, seq: int) -> int:
        """Account for one received message; returns the gap before it (0 if none)."""
        self.received += 1
        if self.last_seq is None:
            self.last_seq = seq
            return 0
        d = seq_delta(seq, self.last_seq)
        if d == 0:
            self.duplicates += 1
            return 0
        if d < 0:
            if -d > RESTART_JUMP:
                self.restarts += 1
                self.last_seq = seq
            else:
                self.late += 1
                self.lost = max(0, self.lost - 1)  # it was counted lost when the gap opened
            return 0
        self.last_seq = seq
        self.lost += d - 1
        return d - 1

    def update_polled(self, seq: int, count: int) -> int:
        """Account for the newest message ``seq`` when the link has received ``count`` so far.

        Returns the number of messages newly found lost since the previous poll.
        """
        if self._last_count is None or self.last_seq is None:
            self._last_count, self.last_seq, self.received = count, seq, count
            return 0
        dcount = count - self._last_count
        if dcount <= 0:
            return 0
        d = seq_delta(seq, self.last_seq)
        self._last_count, self.received = count, self.received + dcount
        if d < 0 and -d > RESTART_JUMP:
            self.restarts += 1
            self.last_seq = seq
            return 0
        self.last_seq = seq
        gap = max(0, d - dcount)
        self.lost += gap
        return gap

    @property
    def received_count(self) -> int | None:
        """The link's receive count at the last poll (polling style only)."""
        return self._last_count

    @property
    def loss_rate(self) -> float:
        """Lost / (received + lost), in [0, 1]; 0 before anything arrived."""
        total = self.received + self.lost
        return self.lost / total if total else 0.0


@dataclass(frozen=True)
class ClientStats:
    """A snapshot of what one client measured."""

    received: int  #: states received
    lost: int  #: states missing from the sequence
    loss_rate: float  #: lost / (received + lost)
    restarts: int  #: sender restarts seen (sequence jumped back)
    age: float | None  #: [s] since the latest state arrived (host monotonic); None if never
    commands_sent: int
    last_command_seq: int | None


class ThimbleClient:
    """The host's handle on one thimble: latest state, gaps, age, and commands.

    Args:
        link: a link opened in the host role for this thimble (Zenoh, serial or CAN).
        ttl: default command time-to-live [s], (0, 10].
        stale_after: a state older than this [s] marks feedback as lost.
        first_seq: sequence number of the first command; default derives it from wall time
            in milliseconds so that a restarted host is ahead of the one before it
            (the device rejects stale and duplicate sequence numbers).
        owns_link: close the link with the client.
        clock: host monotonic clock [s] (the links stamp ``t_rx`` with ``time.monotonic``).
    """

    def __init__(
        self,
        link: Link,
        *,
        ttl: float = COMMAND_TTL_S,
        stale_after: float = 0.1,
        first_seq: int | None = None,
        owns_link: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (0.0 < ttl <= 10.0):
            raise ConfigError("ttl", ttl, "0 < ttl <= 10 s")
        if not stale_after > 0.0:
            raise ConfigError("stale_after", stale_after, "> 0 s")
        self.link = link
        self.device_id: int = int(link.device_id)
        self.ttl = float(ttl)
        self.stale_after = float(stale_after)
        self._clock = clock
        self._owns_link = owns_link
        self._lock = threading.Lock()
        self._seq = (int(time.time() * 1000) if first_seq is None else int(first_seq)) % SEQ_MOD
        self._sent = 0
        self._last_cmd_seq: int | None = None
        self._tracker = SequenceTracker()
        self._latest: State | None = None
        self._t_rx: float | None = None
        self._feedback_lost = True
        self._info_epoch = 0  #: the epoch of the last Info (before any State arrives)
        self._closed = False

    @classmethod
    def open(cls, url: str, device_id: int, *, ttl: float = COMMAND_TTL_S, stale_after: float = 0.1,
             **link_kw: Any) -> ThimbleClient:
        """Open a host-role link by URL (``zenoh``, ``serial://…``, ``can://…``) and wrap it."""
        link = open_link(url, "host", device_id, **link_kw)
        return cls(link, ttl=ttl, stale_after=stale_after, owns_link=True)

    # -- receiving ---------------------------------------------------------------------------
    def poll(self) -> State | None:
        """Refresh from the link's latest-state slot and return the newest state (or None)."""
        rx = self.link.latest(State)
        with self._lock:
            if (rx is not None and rx.count != self._tracker.received_count
                    and isinstance(rx.msg, State)):
                gap = self._tracker.update_polled(rx.msg.seq, rx.count)
                if gap:
                    log.debug("thimble %d: %d state(s) lost before seq %d",
                              self.device_id, gap, rx.msg.seq)
                self._latest, self._t_rx = rx.msg, rx.t_rx
            lost = self._t_rx is None or self._clock() - self._t_rx > self.stale_after
            if lost != self._feedback_lost:
                if lost:
                    log.warning("thimble %d: feedback lost (no state for > %.3f s)",
                                self.device_id, self.stale_after)
                else:
                    log.info("thimble %d: feedback back", self.device_id)
                self._feedback_lost = lost
            return self._latest

    def state(self) -> State | None:
        """The newest state received (polls the link first); None before the first one."""
        return self.poll()

    def age(self) -> float | None:
        """Seconds since the newest state arrived [s, host monotonic]; None if never."""
        self.poll()
        with self._lock:
            return None if self._t_rx is None else self._clock() - self._t_rx

    def stale(self, timeout: float | None = None) -> bool:
        """True when no state arrived within ``timeout`` [s] (default ``stale_after``)."""
        age = self.age()
        return age is None or age > (self.stale_after if timeout is None else timeout)

    @property
    def feedback_lost(self) -> bool:
        """True while the newest state is older than ``stale_after`` (or none came yet)."""
        self.poll()
        return self._feedback_lost

    def stats(self) -> ClientStats:
        """Counters measured so far (polls the link first)."""
        self.poll()
        with self._lock:
            t = self._tracker
            age = None if self._t_rx is None else self._clock() - self._t_rx
            return ClientStats(t.received, t.lost, t.loss_rate, t.restarts, age, self._sent,
                               self._last_cmd_seq)

    # -- commands ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        with self._lock:
            seq = self._seq
            self._seq = (self._seq + 1) % SEQ_MOD
            self._sent += 1
            self._last_cmd_seq = seq
            return seq

    def command(self, alpha: float, beta: float, d: float, *, ttl: float | None = None) -> Command:
        """Send a pose command: tilt ``alpha``, ``beta`` [rad] and press ``d`` [m].

        Returns the command as sent (sequence number, host time, ttl filled in).
        """
        return self._send(CommandMode.POSE, alpha, beta, d, 0.0, ttl)

    def command_pose(self, pose: Sequence[float], *, ttl: float | None = None) -> Command:
        """Send a pose command from ``pose = (alpha [rad], beta [rad], d [m])`` (shape (3,)),
        as the backward mapping (docs/controller.md, care item 4) produces it."""
        if len(pose) != 3:
            raise ValueError(f"pose has {len(pose)} values; allowed: 3 (alpha, beta, d)")
        alpha, beta, d = (float(v) for v in pose)
        return self.command(alpha, beta, d, ttl=ttl)

    def command_force(self, alpha: float, beta: float, force: float, *,
                      ttl: float | None = None) -> Command:
        """Send a force-target command: tilt ``alpha``, ``beta`` [rad], finger force [N]."""
        return self._send(CommandMode.FORCE, alpha, beta, 0.0, force, ttl)

    @property
    def epoch(self) -> int:
        """The device epoch commands echo: the newest State's (else the last Info's; 0 while
        neither arrived, which the device refuses as WRONG_EPOCH)."""
        return self.link.epoch or self._info_epoch

    def version_problem(self) -> str | None:
        """One line naming the thimble's protocol version, this host's and the fix, when the
        link has received frames of another version; None otherwise."""
        return self.link.version_text() if self.link.peer_version is not None else None

    def check_version(self, timeout: float = 1.0) -> Info | None:
        """Ask the thimble's Info and compare its protocol version with this host's: the
        Info (None: no answer within ``timeout`` [s]); :class:`VersionMismatchError` for a thimble
        of another version."""
        return self.info(timeout)

    def _send(self, mode: CommandMode, alpha: float, beta: float, d: float, force: float,
              ttl: float | None) -> Command:
        if self._closed:
            raise LinkError(f"thimble client {self.device_id}: command on a closed client")
        problem = self.version_problem()
        if problem is not None:
            raise VersionMismatchError(problem)
        cmd = Command(
            device_id=self.device_id, seq=self._next_seq(), t_host=self._clock(),
            alpha=float(alpha), beta=float(beta), d=float(d),
            ttl=self.ttl if ttl is None else float(ttl), mode=mode, force_target=float(force),
            epoch=self.epoch,
        )
        validate(cmd)  # ProtocolError (NOT_FINITE, OUT_OF_RANGE) to the caller, not the link
        self.link.send(cmd)
        return cmd

    # -- info --------------------------------------------------------------------------------
    def info(self, timeout: float = 1.0) -> Info | None:
        """Ask the thimble for its :class:`Info`; None if no answer within ``timeout`` [s].

        Zenoh links ask the device's info queryable; serial and CAN links send an
        ``InfoRequest`` that the device answers with an ``Info`` message. A thimble of another
        protocol version (its reply, or any frame it sent, speaks that version; an Info of this
        version with another ``protocol_version``) raises :class:`VersionMismatchError`.
        """
        info = self.link.request_info(timeout)
        problem = self.version_problem()
        if problem is not None:
            raise VersionMismatchError(problem)
        if info is not None:
            if int(info.protocol_version) != PROTOCOL_VERSION:
                raise VersionMismatchError(version_mismatch_text(f"thimble {self.device_id}",
                                                            int(info.protocol_version)))
            self._info_epoch = int(info.epoch)
        return info

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        """Close the client (and its link when it owns it). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._owns_link:
            self.link.close()

    def __enter__(self) -> ThimbleClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
