"""Thimble discovery on Zenoh: liveliness tokens, the state stream and the info queryable.

Every thimble service (and every bridge standing in for a serial or CAN thimble) declares the
liveliness token ``<prefix>/thimble/<id>/alive`` while it runs and publishes its state on
``<prefix>/thimble/<id>/state``; its :class:`~pi_thimble.protocol.Info` answers queries on
``<prefix>/thimble/<id>/info`` (docs/protocol.md).

**Link kind.** The protocol's ``Info`` has no field for the link, so a bridge says it is one
by declaring a second token under the first, ``<prefix>/thimble/<id>/alive/via/<kind>``
(``kind`` = ``serial`` or ``can``), before the ``alive`` token and undeclared after it. A
thimble with only ``alive`` is Zenoh-native. One liveliness subscriber on
``<prefix>/thimble/*/alive/**`` (history on) sees both; a Zenoh-native device needs nothing new.

:class:`ThimbleDirectory` tracks every thimble seen since it opened: id, whether its token is
up, mode, name, firmware and protocol versions (queried once per appearance), link kind, age
of the newest state, and the loss rate from gaps in the state sequence numbers.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pi_thimble.links.zenoh_link import thimble_key as _link_key
from pi_thimble.protocol import (
    PROTOCOL_VERSION,
    Info,
    InfoRequest,
    ProtocolError,
    Reject,
    State,
    decode,
    encode,
    frame_version,
    version_mismatch_text,
)

from host.bridge.client import SequenceTracker

log = logging.getLogger(__name__)

LINK_ZENOH = "zenoh"  #: link kind of a thimble that speaks Zenoh itself
BRIDGED_KINDS = ("serial", "can")  #: link kinds a bridge announces


def thimble_key(prefix: str, device_id: int | str, leaf: str) -> str:
    """``<prefix>/thimble/<id>/<leaf>``; ``device_id`` may be ``*`` (the link's own layout)."""
    return _link_key(prefix, device_id, leaf)  # type: ignore[arg-type]


def via_key(prefix: str, device_id: int, kind: str) -> str:
    """The liveliness key a bridge declares to say how the thimble is really connected."""
    return thimble_key(prefix, device_id, f"alive/via/{kind}")


def parse_key(prefix: str, key: str) -> tuple[int, tuple[str, ...]] | None:
    """Split ``<prefix>/thimble/<id>/<rest…>`` into ``(id, rest)``; None if not one of ours."""
    head = f"{prefix}/thimble/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) < 2 or not parts[0].isdigit():
        return None
    return int(parts[0]), tuple(parts[1:])


@dataclass(frozen=True)
class ThimbleEntry:
    """What the directory knows about one thimble (a snapshot)."""

    device_id: int
    alive: bool  #: its liveliness token is up
    link: str  #: "zenoh" (native) or the bridged kind ("serial", "can")
    info: Info | None  #: from the info queryable; None until answered
    state: State | None  #: newest state
    age: float | None  #: [s] since the newest state arrived (host monotonic); None if none
    received: int  #: states received
    lost: int  #: states missing from the sequence
    loss_rate: float  #: lost / (received + lost)
    bad_frames: int  #: state samples that failed to decode or carried another device id
    first_seen: float  #: [s] host monotonic
    appearances: int  #: times its token came up
    #: Zenoh session ids of the services that declare this id (``alive/by/<zid>`` tokens,
    #: pi_thimble.rig_guard); more than one is a clash of duplicate ids
    owners: tuple[str, ...] = ()
    #: the protocol version of its frames when it is not this host's (None: the same)
    foreign_version: int | None = None

    @property
    def protocol_version(self) -> int | None:
        """The thimble's protocol version: from its Info, else from its frames of another
        version; None while neither is known."""
        if self.foreign_version is not None:
            return self.foreign_version
        return None if self.info is None else int(self.info.protocol_version)

    @property
    def version_mismatch(self) -> bool:
        """It speaks another protocol version than this host (it is not commanded)."""
        v = self.protocol_version
        return v is not None and v != PROTOCOL_VERSION

    def version_text(self) -> str:
        """One line naming both versions and the fix (for a mismatch)."""
        who = f"thimble {self.device_id}" + (f" ({self.name})" if self.name else "")
        return version_mismatch_text(who, self.protocol_version or 0)

    @property
    def clash(self) -> bool:
        """Two or more live services claim this id (they refuse commands until one leaves)."""
        return len(self.owners) > 1

    def clash_text(self) -> str:
        """A one-line report of a clash, naming the thimble."""
        who = f"thimble {self.device_id}" + (f" ({self.name})" if self.name else "")
        return (f"{who}: {len(self.owners)} services claim this id (Zenoh sessions "
                f"{', '.join(self.owners)}); give each thimble its own device.id — until then "
                f"they refuse commands")

    @property
    def bridged(self) -> bool:
        return self.link != LINK_ZENOH

    @property
    def name(self) -> str | None:
        return None if self.info is None else self.info.name

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly view (units in the key names)."""
        s, i = self.state, self.info
        return {
            "id": self.device_id,
            "alive": self.alive,
            "link": self.link,
            "bridged": self.bridged,
            "name": None if i is None else i.name,
            "firmware_version": None if i is None else i.firmware_version,
            "protocol_version": self.protocol_version,
            "protocol_mismatch": self.version_mismatch,
            "mode": None if s is None else s.mode.name,
            "reason": None if s is None else s.reason.name,
            "force_n": None if s is None else s.force,
            "age_s": self.age,
            "received": self.received,
            "lost": self.lost,
            "loss_rate": self.loss_rate,
            "bad_frames": self.bad_frames,
            "services": len(self.owners),
            "clash": self.clash,
        }


@dataclass
class _Record:
    device_id: int
    first_seen: float
    alive: bool = False
    via: set[str] = field(default_factory=set)  #: live "via" tokens
    last_via: str | None = None  #: the bridged kind of the latest appearance, kept when down
    info: Info | None = None
    state: State | None = None
    t_state: float | None = None
    tracker: SequenceTracker = field(default_factory=SequenceTracker)
    bad_frames: int = 0
    appearances: int = 0
    info_next_try: float = 0.0
    info_tries: int = 0
    owners: set[str] = field(default_factory=set)  #: live ``alive/by/<zid>`` tokens
    foreign_version: int | None = None  #: version of its frames when not this host's


class ThimbleDirectory:
    """Tracks every thimble seen on one Zenoh session under ``prefix``.

    Args:
        session: an open Zenoh session (not closed by the directory).
        prefix: the key prefix the thimbles use.
        fetch_info: query each thimble's info when its token comes up.
        info_timeout: [s] per info query.
        on_change: called with the device id after a token or info change (on a Zenoh or
            worker thread: keep it fast).
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        *,
        fetch_info: bool = True,
        info_timeout: float = 1.0,
        on_change: Callable[[int], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.prefix = prefix.rstrip("/")
        self.info_timeout = info_timeout
        self._on_change = on_change
        self._clock = clock
        self._records: dict[int, _Record] = {}
        self._cv = threading.Condition()
        self._closed = False
        self._info_seq = 0
        self._worker: threading.Thread | None = None
        # The worker must exist before the subscribers deliver history.
        if fetch_info:
            self._worker = threading.Thread(target=self._info_loop, name="thimble-info",
                                            daemon=True)
            self._worker.start()
        self._state_sub = session.declare_subscriber(
            thimble_key(self.prefix, "*", "state"), self._on_state)
        self._alive_sub = session.liveliness().declare_subscriber(
            thimble_key(self.prefix, "*", "alive/**"), self._on_alive, history=True)

    # -- Zenoh callbacks (keep short; never query from here) ---------------------------------
    def _record(self, device_id: int) -> _Record:
        rec = self._records.get(device_id)
        if rec is None:
            rec = self._records[device_id] = _Record(device_id, first_seen=self._clock())
        return rec

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = parse_key(self.prefix, str(sample.key_expr))
        if parsed is None:
            return
        device_id, rest = parsed
        put = sample.kind == zenoh.SampleKind.PUT
        with self._cv:
            rec = self._record(device_id)
            if rest == ("alive",):
                if put and not rec.alive:
                    rec.appearances += 1
                    rec.info, rec.info_tries, rec.info_next_try = None, 0, 0.0
                    rec.last_via = min(rec.via) if rec.via else None
                    log.info("thimble %d up", device_id)
                elif not put and rec.alive:
                    log.info("thimble %d down", device_id)
                rec.alive = put
            elif len(rest) == 3 and rest[:2] == ("alive", "via"):
                if put:
                    rec.via.add(rest[2])
                    rec.last_via = rest[2]
                else:
                    rec.via.discard(rest[2])
            elif len(rest) == 3 and rest[:2] == ("alive", "by"):  # duplicate-id guard
                if put:
                    rec.owners.add(rest[2])
                    if len(rec.owners) > 1:
                        log.warning("thimble %d: %d services claim this id", device_id,
                                    len(rec.owners))
                else:
                    rec.owners.discard(rest[2])
            else:
                return
            self._cv.notify_all()
        if self._on_change is not None:
            self._on_change(device_id)

    def _on_state(self, sample: zenoh.Sample) -> None:
        parsed = parse_key(self.prefix, str(sample.key_expr))
        if parsed is None:
            return
        device_id = parsed[0]
        t_rx = self._clock()
        raw = sample.payload.to_bytes()
        foreign: int | None = None
        try:
            msg = decode(raw)
        except ProtocolError as exc:
            msg, why = None, f"{exc.reason.name}: {exc.detail}"
            if exc.reason is Reject.BAD_VERSION:
                foreign = frame_version(raw)
        else:
            why = "" if isinstance(msg, State) and msg.device_id == device_id else (
                f"{type(msg).__name__} for device {getattr(msg, 'device_id', '?')}")
        with self._cv:
            rec = self._record(device_id)
            if foreign is not None:
                rec.foreign_version = foreign
            elif not why:
                rec.foreign_version = None
            if why:
                rec.bad_frames += 1
                log.debug("thimble %d: bad state sample (%s)", device_id, why)
                return
            assert isinstance(msg, State)
            rec.tracker.update(msg.seq)
            rec.state, rec.t_state = msg, t_rx
            self._cv.notify_all()

    # -- info queries, on a worker thread ----------------------------------------------------
    def _info_loop(self) -> None:
        while True:
            with self._cv:
                if self._closed:
                    return
                now = self._clock()
                due = [r.device_id for r in self._records.values()
                       if r.alive and r.info is None and r.info_next_try <= now]
                if not due:
                    waits = [r.info_next_try - now for r in self._records.values()
                             if r.alive and r.info is None]
                    self._cv.wait(timeout=min(waits, default=1.0))
                    continue
            for device_id in due:
                info = self.query_info(device_id, self.info_timeout)
                with self._cv:
                    rec = self._records[device_id]
                    if info is not None:
                        rec.info = info
                    else:
                        rec.info_tries += 1
                        # back off up to 5 s between tries while the token stays up
                        rec.info_next_try = self._clock() + min(5.0, 0.2 * 2 ** rec.info_tries)
                    self._cv.notify_all()
                if info is not None and self._on_change is not None:
                    self._on_change(device_id)

    def query_info(self, device_id: int, timeout: float = 1.0) -> Info | None:
        """Query ``<prefix>/thimble/<id>/info`` once; the first valid ``Info`` or None."""
        self._info_seq = (self._info_seq + 1) % (1 << 32)
        request = encode(InfoRequest(device_id=device_id, seq=self._info_seq))
        try:
            replies = self.session.get(thimble_key(self.prefix, device_id, "info"),
                                       payload=request, timeout=timeout)
            for reply in replies:
                if reply.ok is None:
                    continue
                raw = reply.ok.payload.to_bytes()
                try:
                    msg = decode(raw)
                except ProtocolError as exc:
                    log.debug("thimble %d: bad info reply (%s)", device_id, exc.reason.name)
                    v = frame_version(raw) if exc.reason is Reject.BAD_VERSION else None
                    if v is not None:
                        with self._cv:
                            self._record(device_id).foreign_version = v
                            self._cv.notify_all()
                    continue
                if isinstance(msg, Info) and msg.device_id == device_id:
                    return msg
        except zenoh.ZError as exc:  # session closing under us
            log.debug("thimble %d: info query failed: %s", device_id, exc)
        return None

    # -- reading -----------------------------------------------------------------------------
    def _entry(self, rec: _Record, now: float) -> ThimbleEntry:
        if rec.via:
            link = min(rec.via)
        elif not rec.alive and rec.last_via is not None:
            link = rec.last_via  # a bridged thimble that went away stays "bridged"
        else:
            link = LINK_ZENOH
        t = rec.tracker
        return ThimbleEntry(
            device_id=rec.device_id, alive=rec.alive, link=link, info=rec.info,
            state=rec.state, age=None if rec.t_state is None else now - rec.t_state,
            received=t.received, lost=t.lost, loss_rate=t.loss_rate, bad_frames=rec.bad_frames,
            first_seen=rec.first_seen, appearances=rec.appearances,
            owners=tuple(sorted(rec.owners)), foreign_version=rec.foreign_version,
        )

    def entries(self) -> list[ThimbleEntry]:
        """Every thimble seen so far, by id."""
        with self._cv:
            now = self._clock()
            return [self._entry(r, now) for _, r in sorted(self._records.items())]

    def get(self, device_id: int) -> ThimbleEntry | None:
        with self._cv:
            rec = self._records.get(device_id)
            return None if rec is None else self._entry(rec, self._clock())

    def wait_for(self, predicate: Callable[[list[ThimbleEntry]], bool],
                 timeout: float) -> bool:
        """Block until ``predicate(entries())`` holds or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                now = self._clock()
                if predicate([self._entry(r, now) for _, r in sorted(self._records.items())]):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(timeout=min(left, 0.05))

    def wait_device(self, device_id: int, timeout: float, *, with_info: bool = True,
                    with_state: bool = True) -> ThimbleEntry | None:
        """Wait until ``device_id`` is alive (and has info / a state); its entry or None."""
        def ready(es: list[ThimbleEntry]) -> bool:
            return any(e.device_id == device_id and e.alive
                       and (e.info is not None or not with_info)
                       and (e.state is not None or not with_state) for e in es)

        return self.get(device_id) if self.wait_for(ready, timeout) else None

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the subscribers and stop the info worker. Idempotent."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        for sub in (self._alive_sub, self._state_sub):
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        if self._worker is not None:
            self._worker.join(timeout=self.info_timeout + 1.0)

    def __enter__(self) -> ThimbleDirectory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- duplicate ids (pi_thimble.rig_guard) ---------------------------------------------------
def find_clashes(session: zenoh.Session, prefix: str, device_ids: list[int],
                 timeout: float = 1.0) -> list[ThimbleEntry]:
    """The thimbles among ``device_ids`` that two or more live services claim (waits up to
    ``timeout`` [s] for each id's owner token, then a moment for a second one)."""
    ids = set(device_ids)
    with ThimbleDirectory(session, prefix, fetch_info=False) as d:
        d.wait_for(lambda es: ids <= {e.device_id for e in es if e.owners}, timeout)
        d.wait_for(lambda es: any(e.clash for e in es if e.device_id in ids), 0.2)
        return [e for e in d.entries() if e.device_id in ids and e.clash]
