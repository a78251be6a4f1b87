"""Duplicate device ids refused: a thimble does not go ACTIVE while another live thimble has its
id on the same Zenoh prefix.

Every device-role Zenoh link of a service gets an :class:`IdGuard`: it declares a second
liveliness token under the thimble's own, ``<prefix>/thimble/<id>/alive/by/<zid>`` (``zid``: the
Zenoh session's id, unique per process), and subscribes (with history) to
``<prefix>/thimble/<id>/alive/by/*``. A token with another zid is another live service with
this id: the guard sets the service's ``clash`` (a message naming the other session), the
service then refuses every command (counted as WRONG_DEVICE) so its watchdog takes it to SAFE
and it stays there, and an ERROR is logged. When the other token goes away the clash clears
and commands are accepted again. Both services of a clash refuse: neither obeys commands meant
for "the" thimble with that id.

The host sees the same tokens (``thimble-host devices`` / ``run`` / ``bridge`` report a clash
by name: :mod:`host.bridge.discovery`). Liveliness tokens pass the device's access control
(declarations and liveliness are allowed for every authenticated peer).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

from pi_thimble.links.base import Link
from pi_thimble.links.zenoh_link import ZenohLink

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

OWNER_LEAF = "alive/by"  #: ``<prefix>/thimble/<id>/alive/by/<zid>``


class ClashHolder(Protocol):
    """What a guard reports a clash to: a device service or a bridge (None: no clash)."""

    clash: str | None


def owner_key(prefix: str, device_id: int | str, zid: str) -> str:
    return f"{prefix}/thimble/{device_id}/{OWNER_LEAF}/{zid}"


class IdGuard:
    """The owner token and the clash watch of one device link (see the module docstring)."""

    def __init__(self, session: zenoh.Session, prefix: str, device_id: int, service: ClashHolder,
                 own: set[str] | None = None) -> None:
        import zenoh

        self.session = session
        self.prefix = prefix
        self.device_id = device_id
        self.service = service
        self.zid = str(session.zid())
        #: every session of this service (a service with several Zenoh links is not a clash
        #: with itself)
        self.own = own if own is not None else {self.zid}
        self.own.add(self.zid)
        self._others: set[str] = set()
        self._lock = threading.Lock()
        self._put = zenoh.SampleKind.PUT
        self._entities: list[zenoh.LivelinessToken | zenoh.Subscriber[None]] = []
        self._entities.append(session.liveliness().declare_token(
            owner_key(prefix, device_id, self.zid)))
        self._entities.append(session.liveliness().declare_subscriber(
            owner_key(prefix, device_id, "*"), self._on_owner, history=True))

    @classmethod
    def attach(cls, link: Link, service: ClashHolder,
               own: set[str] | None = None) -> IdGuard | None:
        """A guard for a device-role :class:`ZenohLink` (None for other links)."""
        if not isinstance(link, ZenohLink):
            return None
        return cls(link.session, link.prefix, link.device_id, service, own)

    @classmethod
    def attach_all(cls, links: Sequence[Link], service: ClashHolder) -> list[IdGuard]:
        """Guards for every Zenoh link of one service, knowing all of its sessions first."""
        zlinks = [lk for lk in links if isinstance(lk, ZenohLink)]
        own = {str(lk.session.zid()) for lk in zlinks}
        return [cls(lk.session, lk.prefix, lk.device_id, service, own) for lk in zlinks]

    @property
    def others(self) -> set[str]:
        with self._lock:
            return set(self._others)

    def _on_owner(self, sample: zenoh.Sample) -> None:
        try:
            zid = str(sample.key_expr).rsplit("/", 1)[-1]
            if zid in self.own:
                return
            with self._lock:
                if sample.kind == self._put:
                    self._others.add(zid)
                else:
                    self._others.discard(zid)
                others = sorted(self._others)
            if others:
                msg = (f"device id {self.device_id} is also served by Zenoh session "
                       f"{', '.join(others)} on prefix {self.prefix!r}: commands refused "
                       f"(SAFE) until only one thimble has this id")
                if self.service.clash != msg:
                    log.error("%s", msg)
                self.service.clash = msg
            elif self.service.clash is not None:
                log.warning("device id %d: the other service with this id is gone: commands "
                            "accepted again", self.device_id)
                self.service.clash = None
        except Exception:  # never let anything out of a zenoh callback
            log.exception("id guard of thimble %d", self.device_id)

    def close(self) -> None:
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception as exc:  # noqa: BLE001 - closing: undeclare the rest regardless
                log.debug("id guard of thimble %d: undeclare failed: %s", self.device_id, exc)
        self._entities = []
