"""The Zenoh link: one thimble's keys under a prefix, on an open session.

Key expressions (``<id>`` is the decimal device id)::

    <prefix>/thimble/<id>/cmd     Command      host → device  put, Priority.REAL_TIME,
                                                              CongestionControl.DROP, express
    <prefix>/thimble/<id>/state   State        device → host  put, Priority.DATA_HIGH,
                                                              CongestionControl.DROP, express
    <prefix>/thimble/<id>/info    Info         queryable on the device; the query's payload
                                               is empty or one InfoRequest; the reply is an Info
    <prefix>/thimble/<id>/alive   liveliness token held by the device while its session lives

Each key carries one message type. A device link takes only Commands on ``cmd``; a host link
only States on ``state``; anything else that decodes (an InfoRequest or a State on ``cmd``, an
Info on ``state``) is counted BAD_TYPE and dropped. An info query whose payload is not an
InfoRequest (a Command, anything else) is counted BAD_TYPE, logged, answered with an error
reply and never delivered; one for another device id is counted WRONG_DEVICE and gets an error
reply. Info replies (host) are taken only when they hold an Info.

Why: commands and states are periodic and only the newest matters, so a sample that cannot be
sent now is dropped rather than queued (DROP), and is sent at once rather than batched
(express). Commands get the highest priority so a busy state stream never delays them.
Subscribers take samples in Zenoh's callback thread and only decode and store them.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, TypeAlias

from pi_thimble.errors import LinkError
from pi_thimble.links.base import InfoProvider, Link, OnMessage, Role
from pi_thimble.protocol import (
    Command,
    Info,
    InfoRequest,
    Message,
    ProtocolError,
    Reject,
    State,
    decode,
    encode,
    frame_version,
)
from pi_thimble.zenoh_config import make_config

if TYPE_CHECKING:
    import zenoh

    #: what the link declares on its session (undeclared on close)
    Entity: TypeAlias = (zenoh.Publisher | zenoh.Subscriber[None] | zenoh.Queryable[None]
                         | zenoh.LivelinessToken)

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "pt"
#: a rejected info query is logged the first time and then every this many times
QUERY_LOG_EVERY = 100


def thimble_key(prefix: str, device_id: int, leaf: str) -> str:
    """``<prefix>/thimble/<id>/<leaf>`` (leaf: "cmd", "state", "info", "alive")."""
    return f"{prefix}/thimble/{device_id}/{leaf}"


class ZenohLink(Link):
    """A device- or host-role link over Zenoh.

    session_or_config: an open ``zenoh.Session`` (shared, not closed by the link) or a
    ``zenoh.Config`` (the link opens and owns the session), or None for
    :func:`pi_thimble.zenoh_config.make_config` defaults. prefix: the first key chunk(s).
    info_provider (device): answers info queries; without it the last Info passed to send()
    is served.
    """

    kind = "zenoh"

    def __init__(
        self,
        session_or_config: zenoh.Session | zenoh.Config | None,
        prefix: str = DEFAULT_PREFIX,
        role: Role = "host",
        device_id: int = 0,
        on_message: OnMessage | None = None,
        info_provider: InfoProvider | None = None,
        info_timeout: float = 1.0,
    ) -> None:
        super().__init__(role, device_id, on_message, info_provider)
        import zenoh

        self.prefix = prefix
        self.info_timeout = info_timeout
        self.keys = {
            leaf: thimble_key(prefix, device_id, leaf) for leaf in ("cmd", "state", "info", "alive")
        }
        self._entities: list[Entity] = []
        self._info: Info | None = None
        self._alive: bool | None = None
        self._bad_queries = 0
        #: the one message type this link takes on its subscribed key
        self._key_type: type = Command if role == "device" else State
        self._own = not isinstance(session_or_config, zenoh.Session)
        self._session: zenoh.Session
        try:
            for k in self.keys.values():
                zenoh.KeyExpr(k)
        except (zenoh.ZError, ValueError) as e:
            raise LinkError(f"zenoh prefix {prefix!r} gives an invalid key expression: {e}") from e
        try:
            if isinstance(session_or_config, zenoh.Session):
                self._session = session_or_config
            else:
                conf = session_or_config if session_or_config is not None else make_config()
                self._session = zenoh.open(conf)
            self._declare()
        except zenoh.ZError as e:
            self._release()
            raise LinkError(f"zenoh link for thimble {device_id} could not open: {e}") from e

    def _declare(self) -> None:
        import zenoh

        s = self._session
        k = self.keys
        self._sample_put = zenoh.SampleKind.PUT  # before any callback can fire
        if self.role == "device":
            self._pub = s.declare_publisher(
                k["state"], priority=zenoh.Priority.DATA_HIGH,
                congestion_control=zenoh.CongestionControl.DROP, express=True,
            )
            self._entities += [
                self._pub,
                s.declare_subscriber(k["cmd"], self._on_sample),
                s.declare_queryable(k["info"], self._on_query),
                s.liveliness().declare_token(k["alive"]),
            ]
        else:
            self._pub = s.declare_publisher(
                k["cmd"], priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP, express=True,
            )
            self._entities += [
                self._pub,
                s.declare_subscriber(k["state"], self._on_sample),
                s.liveliness().declare_subscriber(k["alive"], self._on_alive, history=True),
            ]

    # ------------------------------------------------------------------ receive (zenoh threads)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()  # the cheapest ZBytes → bytes (bytes(): 2×)
        except Exception:  # never let anything out of a zenoh callback
            log.exception("zenoh sample without a readable payload")
            return
        try:
            msg = decode(payload)
        except ProtocolError as e:
            self._reject_frame(e, payload)
            return
        if type(msg) is not self._key_type:  # one message type per key
            self._reject(Reject.BAD_TYPE)
            return
        self._deliver(msg)

    def _query_rejected(self, query: zenoh.Query, reason: Reject, what: str) -> None:
        self._reject(reason)
        with self._lock:
            self._bad_queries += 1
            n = self._bad_queries
        if n == 1 or n % QUERY_LOG_EVERY == 0:
            log.warning("%s: info query rejected (%s): %s (%d so far)", self.describe(),
                        reason.name, what, n)
        query.reply_err(f"{reason.name}: {what}".encode())

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            if payload is not None:
                raw = payload.to_bytes()
                if raw:
                    try:
                        msg = decode(raw)
                    except ProtocolError as e:
                        if e.reason is Reject.BAD_VERSION:  # an old (or newer) host: named
                            v = frame_version(raw)
                            if v is not None:
                                self._note_version(v)
                            self._query_rejected(query, e.reason, self.version_text() or
                                                 f"bad InfoRequest: {e.detail}")
                            return
                        self._query_rejected(query, e.reason, f"bad InfoRequest: {e.detail}")
                        return
                    if type(msg) is not InfoRequest:  # a Command here is never applied
                        self._query_rejected(query, Reject.BAD_TYPE,
                                             f"the payload is a {type(msg).__name__}, "
                                             "not an InfoRequest")
                        return
                    if msg.device_id != self.device_id:
                        self._query_rejected(query, Reject.WRONG_DEVICE,
                                             f"InfoRequest for device {msg.device_id}, this "
                                             f"is {self.device_id}")
                        return
                    self._deliver(msg, answer_info=False)
            info = self.info_provider() if self.info_provider is not None else self._info
            if info is None:
                query.reply_err(b"no info available")
                return
            query.reply(self.keys["info"], encode(info))
        except Exception:  # a Zenoh query callback: nothing may escape into Zenoh's thread
            log.exception("%s: info query failed", self.describe())

    def _on_reply(self, reply: zenoh.Reply) -> None:
        try:
            sample = reply.ok
            if sample is None:
                log.warning("%s: info query answered with an error", self.describe())
                return
            raw = sample.payload.to_bytes()
            try:
                msg = decode(raw)
            except ProtocolError as e:
                self._reject_frame(e, raw)
                if e.reason is Reject.BAD_VERSION:
                    with self._info_cv:  # request_info waits: it learns the version at once
                        self._info_cv.notify_all()
                return
            if type(msg) is not Info:  # a State in a reply never becomes the latest State
                self._reject(Reject.BAD_TYPE)
                return
            self._deliver(msg)
        except Exception:  # a Zenoh reply callback: nothing may escape into Zenoh's thread
            log.exception("%s: info reply failed", self.describe())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            self._alive = sample.kind == self._sample_put
        except Exception:  # a Zenoh liveliness callback: nothing may escape into Zenoh's thread
            log.exception("%s: liveliness sample failed", self.describe())

    # ------------------------------------------------------------------ interface

    def request_info(self, timeout: float = 1.0) -> Info | None:
        """Host side: query the device's info queryable, wait up to ``timeout`` [s]."""
        self.info_timeout = max(float(timeout), 0.05)  # the query lives as long as the wait
        return super().request_info(timeout)

    @property
    def alive(self) -> bool | None:
        """Host: whether the device's liveliness token is present (None: never seen)."""
        return self._alive

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session in use."""
        return self._session

    def _send(self, msg: Message) -> bool:
        t = type(msg)
        if t is Command or t is State:  # the periodic ones: one put on the declared publisher
            try:
                self._pub.put(encode(msg))
                return True
            except ProtocolError:
                raise
            except Exception as e:  # noqa: BLE001 - session closed or transport refused: False
                log.debug("%s: send failed: %s", self.describe(), e)
                return False
        try:
            if isinstance(msg, Info):
                self._info = msg  # served by the queryable
                return True
            if isinstance(msg, InfoRequest):
                self._session.get(
                    self.keys["info"], self._on_reply, payload=encode(msg),
                    timeout=self.info_timeout,
                )
                return True
            self._pub.put(encode(msg))
            return True
        except ProtocolError:
            raise
        except Exception as e:  # noqa: BLE001 - session closed or transport refused: False
            log.debug("%s: send failed: %s", self.describe(), e)
            return False

    def describe(self) -> str:
        return "zenoh"

    def __repr__(self) -> str:
        return f"<ZenohLink zenoh:{self.keys['state'].rsplit('/', 1)[0]} role={self.role} " \
            f"{'closed' if self.closed else 'open'}>"

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - closing: keep closing the rest
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()
        if self._own and getattr(self, "_session", None) is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001 - closing: keep closing the rest
                log.debug("session close failed", exc_info=True)


__all__ = ["DEFAULT_PREFIX", "ZenohLink", "thimble_key"]
