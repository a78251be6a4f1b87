"""The one small link interface shared by the Zenoh, serial and CAN links, device and host.

A :class:`Link` sends protocol messages and keeps, per message class, only the newest one it
received (:meth:`Link.latest`): no queues, nothing that can grow, and the receive thread never
waits on the application. Every received byte either becomes a message or is counted in
:attr:`Link.stats` by its :class:`~pi_thimble.protocol.Reject` reason; nothing raises out of a
receive loop.

Roles: a ``"device"`` link receives Command and InfoRequest and sends State and Info; a
``"host"`` link the reverse. A received message of the wrong direction is counted as BAD_TYPE,
one for another device id as WRONG_DEVICE; both are dropped. (A device adds the link's
``stats.rejected`` to its own acceptance counters when it reports State.rejected.)
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

from pi_thimble.errors import LinkError
from pi_thimble.protocol import (
    N_REJECT,
    PROTOCOL_VERSION,
    Command,
    Info,
    InfoRequest,
    Message,
    ProtocolError,
    Reject,
    State,
    decode,
    frame_version,
    version_mismatch_text,
)

log = logging.getLogger(__name__)
_monotonic = time.monotonic
_new = object.__new__

Role = Literal["device", "host"]
ROLES: tuple[str, ...] = ("device", "host")
RECEIVES: dict[str, tuple[type, ...]] = {"device": (Command, InfoRequest), "host": (State, Info)}
SENDS: dict[str, tuple[type, ...]] = {"device": (State, Info), "host": (Command, InfoRequest)}

OnMessage = Callable[[Message], None]
InfoProvider = Callable[[], Info | None]  #: None: no Info to give yet (no reply is sent)


class EpochTracker:
    """The device epoch a host's Commands echo, from the States received (host role).

    A State of another epoch is taken at once when its seq is higher than any seen with the
    current one (an idle spell renews the epoch while seq goes on). A lower seq is either a
    restarted device (a new random epoch, seq from 0) or an old State delayed or reordered on
    its way (a lossy or reordering link): the epoch before the current one is never taken back
    (a device draws each epoch at random, so it does not come again), and any other is taken
    once a second, later State confirms it (two States of it with increasing seq; a duplicated
    frame does not count twice). Without this, one late State of the old epoch after an idle
    spell turned the host's next Commands into WRONG_EPOCH until the next State, long enough
    for the device's watchdog.
    """

    __slots__ = ("epoch", "seq", "previous", "candidate", "candidate_seq")

    def __init__(self) -> None:
        self.epoch = 0
        self.seq = -1
        self.previous: int | None = None
        self.candidate: int | None = None
        self.candidate_seq = -1

    def state(self, epoch: int, seq: int) -> None:
        """A State of ``epoch`` with sequence number ``seq`` was received."""
        if epoch == self.epoch:
            self.seq = max(self.seq, seq)
            return
        if epoch == self.previous:
            return  # the old epoch, late: never taken back (a new epoch is drawn at random)
        if self.epoch == 0 or seq > self.seq:
            self._take(epoch, seq)
        elif epoch == self.candidate and seq > self.candidate_seq:
            self._take(epoch, seq)  # confirmed by a second, later State: a restart
        else:
            self.candidate, self.candidate_seq = epoch, seq

    def _take(self, epoch: int, seq: int) -> None:
        self.previous = self.epoch if self.epoch else None
        self.epoch, self.seq = epoch, seq
        self.candidate, self.candidate_seq = None, -1


@dataclass(frozen=True)
class Received:
    """The newest message of one class: msg, t_rx [s, time.monotonic()], count received so far."""

    msg: Message
    t_rx: float
    count: int

    def age(self, now: float | None = None) -> float:
        """Seconds since it arrived [s]."""
        return (time.monotonic() if now is None else now) - self.t_rx


@dataclass(frozen=True)
class LinkStats:
    """A snapshot of a link's counters.

    received: messages accepted; rejected: counts by Reject (length N_REJECT); seq_gaps:
    sequence numbers skipped (messages lost); out_of_order: messages whose seq was not newer
    than the last one (duplicates, reordering, sender restarts); last_rx [s, monotonic] of the
    last accepted message or None; sent / send_dropped: messages handed to the transport and
    messages it refused (congestion, port errors); callback_errors: exceptions raised by
    on_message (logged, swallowed).
    """

    received: int
    rejected: tuple[int, ...]
    seq_gaps: int
    out_of_order: int
    last_rx: float | None
    sent: int
    send_dropped: int
    callback_errors: int

    @property
    def bad_frames(self) -> int:
        """Total rejected messages and frames."""
        return sum(self.rejected)

    def rejected_by_name(self) -> dict[str, int]:
        """Non-zero rejection counts keyed by Reject name."""
        return {Reject(i).name: n for i, n in enumerate(self.rejected) if n}


class Link(ABC):
    """Send protocol messages, keep the newest received one per class, count everything.

    role: "device" or "host"; device_id: the thimble this link talks to or for (u16);
    on_message: called on the receive thread right after a message is accepted (keep it fast,
    it must not block); info_provider: on a device link, called to answer an InfoRequest.
    Use as a context manager; close() is idempotent.
    """

    kind: ClassVar[str] = "link"

    def __init__(
        self,
        role: Role,
        device_id: int,
        on_message: OnMessage | None = None,
        info_provider: InfoProvider | None = None,
    ) -> None:
        if role not in ROLES:
            raise LinkError(f"role={role!r}; allowed {ROLES}")
        if isinstance(device_id, bool) or not isinstance(device_id, int) or not (
            0 <= device_id <= 0xFFFF
        ):
            raise LinkError(f"device_id={device_id!r}; allowed integers 0..65535")
        self.role: Role = role
        self.device_id = device_id
        self.on_message = on_message
        self.info_provider = info_provider
        self._lock = threading.Lock()
        self._info_cv = threading.Condition(self._lock)
        self._latest: dict[type, Received] = {}
        self._last_seq: dict[type, int] = {}
        self._received = 0
        self._rejected = [0] * N_REJECT
        self._gaps = 0
        self._ooo = 0
        self._last_rx: float | None = None
        self._sent = 0
        self._dropped = 0
        self._cb_errors = 0
        self._req_seq = 0
        self._peer_version: int | None = None
        self._version_refused = 0
        #: host role: the epoch commands echo (``epoch``), the highest State seq seen with
        #: it, the one before it, and a new epoch seen once at a lower seq (EpochTracker)
        self._epoch = EpochTracker()
        self._closed = False
        self._receives = RECEIVES[role]
        self._sends = SENDS[role]

    # ------------------------------------------------------------------ public interface

    def send(self, msg: Message) -> bool:
        """Encode and send ``msg``; never blocks long. Returns False if the transport dropped it.

        Raises LinkError for a message this role does not send or a closed link, and
        ProtocolError for a message the protocol does not allow.
        """
        if self._closed:
            raise LinkError(f"{self.describe()}: send on a closed link")
        if not isinstance(msg, self._sends):
            raise LinkError(
                f"{self.describe()}: a {self.role} link sends "
                f"{[c.__name__ for c in SENDS[self.role]]}, not {type(msg).__name__}"
            )
        ok = self._send(msg)
        with self._lock:
            if ok:
                self._sent += 1
            else:
                self._dropped += 1
        return ok

    def latest(self, kind: type) -> Received | None:
        """The newest received message of class ``kind`` (Command, State, Info, InfoRequest)."""
        return self._latest.get(kind)

    @property
    def stats(self) -> LinkStats:
        """A consistent snapshot of the counters."""
        with self._lock:
            return LinkStats(
                received=self._received,
                rejected=tuple(self._rejected),
                seq_gaps=self._gaps,
                out_of_order=self._ooo,
                last_rx=self._last_rx,
                sent=self._sent,
                send_dropped=self._dropped,
                callback_errors=self._cb_errors,
            )

    def rejected_counts(self) -> tuple[int, ...]:
        """The rejection counters by Reject (length N_REJECT): ``stats.rejected`` alone."""
        with self._lock:
            return tuple(self._rejected)

    @property
    def epoch(self) -> int:
        """Host role: the device's current epoch, which every Command must echo (0 before the
        first State: the device refuses it as WRONG_EPOCH); :class:`EpochTracker` says how a
        late, reordered State of an older epoch is kept from taking it back."""
        with self._lock:
            return self._epoch.epoch

    @property
    def peer_version(self) -> int | None:
        """The protocol version of the last frame of *another* version received (counted
        BAD_VERSION); None while every frame spoke this side's version."""
        return self._peer_version

    def version_text(self) -> str | None:
        """One line naming the peer's version, this side's and the fix; None without a
        mismatch."""
        v = self._peer_version
        if v is None:
            return None
        if self.role == "host":
            return version_mismatch_text(f"thimble {self.device_id}", v)
        fix = ("update that host (git pull, make env)" if v < PROTOCOL_VERSION else
               "update this thimble: thimble-host deploy <user>@<pi> --config <its config>")
        return (f"{self.describe()}: a peer speaks protocol version {v}, thimble "
                f"{self.device_id} speaks {PROTOCOL_VERSION}: {fix}")

    def request_info(self, timeout: float = 1.0) -> Info | None:
        """Host side: ask the device for its Info and wait up to ``timeout`` [s] for it."""
        if self.role != "host":
            raise LinkError(f"{self.describe()}: request_info is for host links")
        with self._lock:
            before = self._latest.get(Info)
            n0 = before.count if before else 0
            v0 = self._version_refused
            self._req_seq = (self._req_seq + 1) & 0xFFFF_FFFF
            seq = self._req_seq
        self.send(InfoRequest(device_id=self.device_id, seq=seq))
        deadline = time.monotonic() + timeout
        with self._info_cv:
            while True:
                cur = self._latest.get(Info)
                if cur is not None and cur.count > n0:
                    return cur.msg  # type: ignore[return-value]
                if self._version_refused > v0:  # answered in another version: peer_version
                    return None
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._info_cv.wait(left)

    @property
    def closed(self) -> bool:
        """True once close() was called."""
        return self._closed

    def close(self) -> None:
        """Stop receiving and release the transport; safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._info_cv.notify_all()
        try:
            self._close()
        except Exception:  # closing must not fail the caller's shutdown path
            log.exception("%s: error while closing", self.describe())

    @abstractmethod
    def describe(self) -> str:
        """Short transport name for people: "zenoh", "serial:/dev/pts/3", "can:virtual/x"."""

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.describe()} role={self.role} " \
            f"device={self.device_id} {state}>"

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ for transports

    @abstractmethod
    def _send(self, msg: Message) -> bool:
        """Put one message on the transport; False when it was dropped."""

    @abstractmethod
    def _close(self) -> None:
        """Release the transport (called once)."""

    def _on_bytes(self, payload: bytes, t_rx: float | None = None) -> None:
        """Decode one received payload and deliver it, counting a rejection instead of raising."""
        try:
            msg = decode(payload)
        except ProtocolError as e:
            self._reject_frame(e, payload)
            return
        self._deliver(msg, t_rx)

    def _reject(self, reason: Reject) -> None:
        with self._lock:
            self._rejected[int(reason)] += 1

    def _reject_frame(self, e: ProtocolError, payload: bytes) -> None:
        """Count a frame that did not decode; one of another protocol version is also
        remembered and named (:meth:`_note_version`)."""
        self._reject(e.reason)
        if e.reason is Reject.BAD_VERSION:
            v = frame_version(payload)
            if v is not None:
                self._note_version(v)

    def _note_version(self, version: int) -> None:
        """A frame of protocol ``version`` (not this side's) arrived: remembered as
        :attr:`peer_version` and logged by name, the first time and every 1000th."""
        with self._lock:
            self._peer_version = version
            self._version_refused += 1
            n = self._version_refused
        if n == 1 or n % 1000 == 0:
            log.warning("%s (%d frames of version %d refused so far)", self.version_text(), n,
                        version)

    def _deliver(self, msg: Message, t_rx: float | None = None, answer_info: bool = True) -> None:
        """Accept one decoded message: role and device checks, gaps, latest, callbacks."""
        if self._closed:
            return
        now = _monotonic() if t_rx is None else t_rx
        cls = type(msg)
        if not isinstance(msg, self._receives):
            self._reject(Reject.BAD_TYPE)
            return
        if msg.device_id != self.device_id:
            self._reject(Reject.WRONG_DEVICE)
            return
        if self._peer_version is not None:  # the peer speaks this side's version again
            self._peer_version = None
        seq = getattr(msg, "seq", None)
        latest = self._latest
        rx = _new(Received)
        with self._lock:
            if seq is not None:
                last = self._last_seq.get(cls)
                if last is not None:
                    if seq > last + 1:
                        self._gaps += seq - last - 1
                    elif seq <= last:
                        self._ooo += 1
                self._last_seq[cls] = seq
            self._received += 1
            self._last_rx = now
            prev = latest.get(cls)
            # Received is frozen: its dict is filled at once rather than field by field
            # through object.__setattr__ (same instance, a fraction of the cost per message)
            rx.__dict__.update(msg=msg, t_rx=now, count=(prev.count if prev else 0) + 1)
            latest[cls] = rx
            if cls is State:
                assert isinstance(msg, State) and seq is not None
                self._epoch.state(int(msg.epoch), int(seq))
            if cls is Info:
                self._info_cv.notify_all()
        cb = self.on_message
        if cb is not None:
            try:
                cb(msg)
            except Exception:  # the receiver's callback: counted, logged
                with self._lock:
                    self._cb_errors += 1
                    n = self._cb_errors
                if n == 1 or n % 1000 == 0:
                    log.exception("%s: on_message raised (%d so far)", self.describe(), n)
        if answer_info and cls is InfoRequest and self.info_provider is not None:
            self._answer_info()

    def _answer_info(self) -> None:
        try:
            info = self.info_provider() if self.info_provider else None
            if info is not None:
                self.send(info)
        except Exception:  # noqa: BLE001 - answering is best effort: the receive thread must go on
            log.exception("%s: could not answer an InfoRequest", self.describe())


__all__ = [
    "InfoProvider", "Link", "LinkStats", "OnMessage", "RECEIVES", "ROLES", "Received", "Role",
    "SENDS",
]
