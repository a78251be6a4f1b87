"""Serial / CAN ↔ Zenoh bridge: a wired thimble appears on Zenoh like a Zenoh-native one.

Two links of the same interface, one per side, for the same device id:

- device-facing: a serial or CAN link in the **host** role (it receives State and Info, sends
  Command and InfoRequest);
- Zenoh-facing: a :class:`~pi_thimble.links.zenoh_link.ZenohLink` in the **device** role (it
  publishes State, declares the liveliness token, answers info queries, receives Command).

States go device → Zenoh, commands go Zenoh → device, info queries are answered from the
device's own Info (asked for over the wire when the device is first heard from). The
Zenoh-facing link, hence the ``alive`` token, exists only while the device is heard from:
it is opened when a state arrives and closed after ``silence_timeout`` without one; after
``reopen_after`` of silence the device-facing link itself is reopened (periodically), so an
adapter that was unplugged and plugged back in is picked up again. Before
it, the bridge declares ``<prefix>/thimble/<id>/alive/via/<kind>`` so that discovery can tell
a bridged thimble from a native one (host.bridge.discovery).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import zenoh
from pi_thimble.errors import LinkError, ThimbleError
from pi_thimble.links import open_link
from pi_thimble.links.base import Link
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Command, Info, InfoRequest, Reject, State
from pi_thimble.rig_guard import IdGuard

from host.bridge.discovery import via_key

log = logging.getLogger(__name__)


_PYSERIAL_SCHEMES = ("loop://", "socket://", "rfc2217://", "spy://", "alt://", "hwgrep://")


def link_kind(url: str) -> str:
    """``serial`` or ``can`` from a device URL, as :func:`pi_thimble.links.open_link` reads it."""
    if url.startswith("can://"):
        return "can"
    if url.startswith(("serial:", "/dev/", *_PYSERIAL_SCHEMES)):
        return "serial"
    raise ValueError(f"device url {url!r} is not allowed; allowed: serial://<port>, "
                     "serial:<port>, /dev/<port>, loop://, can://socketcan/<channel>, "
                     "can://virtual/<channel>")


@dataclass(frozen=True)
class BridgeStats:
    states_forwarded: int  #: device → Zenoh
    commands_forwarded: int  #: Zenoh → device
    ups: int  #: times the Zenoh side came up
    downs: int  #: times it went down because the device fell silent
    reopens: int  #: times the device-facing link was reopened after silence
    up: bool
    has_info: bool


class Bridge:
    """Bridge one serial or CAN thimble onto Zenoh (see the module docstring).

    Args:
        device_url: ``serial:///dev/ttyUSB0``, a pty path URL, ``can://socketcan/can0``,
            ``can://virtual/<channel>``.
        session: an open Zenoh session (not closed by the bridge).
        prefix: Zenoh key prefix.
        device_id: the thimble's id (u16), the same on both sides.
        silence_timeout: [s] without a state before the thimble is withdrawn from Zenoh.
        info_wait: [s] to wait for the device's Info before appearing on Zenoh without it.
        reopen_after: [s] of silence after which the device-facing link is closed and opened
            again (a USB adapter unplugged and plugged back), retried at this period;
            None: never.
        link_kw: passed to the device-facing link (e.g. ``baud``).
    """

    def __init__(
        self,
        device_url: str,
        session: zenoh.Session,
        prefix: str,
        device_id: int,
        *,
        silence_timeout: float = 0.5,
        info_wait: float = 1.0,
        reopen_after: float | None = 2.0,
        **link_kw: Any,
    ) -> None:
        self.kind = link_kind(device_url)
        self.device_url = device_url
        self.session = session
        self.prefix = prefix.rstrip("/")
        self.device_id = int(device_id)
        self.silence_timeout = silence_timeout
        self.info_wait = info_wait
        self.reopen_after = reopen_after
        self._link_kw = link_kw
        self._lock = threading.Lock()
        self._zlink: ZenohLink | None = None
        self._via: zenoh.LivelinessToken | None = None
        self._info: Info | None = None
        self._info_event = threading.Event()
        self._info_seq = 0
        self._t_heard: float | None = None
        self._epoch = 0  #: the device epoch of its newest State
        self._t_first_heard: float | None = None
        self._n_states = self._n_cmds = self._ups = self._downs = self._reopens = 0
        self._stop = threading.Event()
        self._dev: Link | None = None
        self._t_opened = 0.0
        # --- duplicate ids (pi_thimble.rig_guard): set while another live service has this
        # id; commands are then not forwarded ---
        self.clash: str | None = None
        self._guard: IdGuard | None = None
        self._n_refused = 0
        self._wrong_ids = 0  # WRONG_DEVICE frames of device links already closed
        # --- end duplicate ids ---
        self._open_device()  # the first open raises: a wrong port or bus is the caller's error
        self._thread = threading.Thread(target=self._supervise, name=f"bridge-{device_id}",
                                        daemon=True)
        self._thread.start()
        log.info("bridging %s thimble %d at %s onto %s/thimble/%d", self.kind, self.device_id,
                 device_url, self.prefix, self.device_id)

    def _open_device(self) -> None:
        self._dev = open_link(self.device_url, "host", self.device_id,
                              on_message=self._from_device, **self._link_kw)
        self._t_opened = time.monotonic()

    def _reopen_device(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            self._wrong_ids += self._wrong_id_count(dev)  # id mismatch: kept across reopens
            dev.close()
        self._reopens += 1
        try:
            self._open_device()
            log.info("thimble %d: reopened %s", self.device_id, self.device_url)
        except ThimbleError as exc:
            self._t_opened = time.monotonic()  # try again after reopen_after
            if self._reopens == 1 or self._reopens % 30 == 0:
                log.warning("thimble %d: cannot reopen %s: %s", self.device_id,
                            self.device_url, exc)

    def _send_device(self, msg: Command | InfoRequest) -> None:
        dev = self._dev
        if dev is None:
            return
        try:
            dev.send(msg)
        except LinkError:  # closed under us by a reopen
            pass

    # -- the two directions --------------------------------------------------------------
    def _from_device(self, msg: object) -> None:
        if isinstance(msg, State):
            with self._lock:
                self._epoch = msg.epoch
                self._t_heard = time.monotonic()
                if self._t_first_heard is None:
                    self._t_first_heard = self._t_heard
                z = self._zlink
                if z is not None:
                    z.send(msg)
                    self._n_states += 1
        elif isinstance(msg, Info):
            self._info = msg
            self._info_event.set()

    def _from_zenoh(self, msg: object) -> None:
        if isinstance(msg, Command) and self.clash is not None:  # duplicate ids: refuse
            self._n_refused += 1
            return
        if isinstance(msg, Command):
            self._send_device(msg)
            self._n_cmds += 1
        elif isinstance(msg, InfoRequest):
            self._send_device(msg)

    def _request_info(self) -> None:
        self._info_seq = (self._info_seq + 1) % (1 << 32)
        self._info_event.clear()
        self._send_device(InfoRequest(device_id=self.device_id, seq=self._info_seq))

    def _info_provider(self) -> Info | None:
        if self._info is None:  # not answered yet: ask, briefly
            self._request_info()
            self._info_event.wait(0.3)
        info = self._info
        if info is not None and self._epoch and info.epoch != self._epoch:
            # the device drew a new epoch since its Info: answer with the current one
            info = replace(info, epoch=self._epoch)
        return info

    # -- bringing the Zenoh side up and down -----------------------------------------------
    def _supervise(self) -> None:
        info_asked = 0.0
        while not self._stop.wait(0.02):
            now = time.monotonic()
            with self._lock:
                heard = self._t_heard is not None and now - self._t_heard < self.silence_timeout
                first = self._t_first_heard
                up = self._zlink is not None
            if heard and not up:
                if self._info is None and now - info_asked > 0.2:
                    self._request_info()
                    info_asked = now
                if self._info is not None or (first is not None and now - first > self.info_wait):
                    self._up()
            elif not heard and up:
                self._down()
                with self._lock:
                    self._t_first_heard = None
                self._info = None  # ask again: the device may have been replaced
            if not heard and self.reopen_after is not None:
                quiet_since = max(self._t_heard or 0.0, self._t_opened)
                if now - quiet_since > self.reopen_after:
                    self._reopen_device()

    def _up(self) -> None:
        # via first: discovery must never see this thimble as native, not even briefly
        via = self.session.liveliness().declare_token(
            via_key(self.prefix, self.device_id, self.kind))
        zlink = ZenohLink(self.session, self.prefix, "device", self.device_id,
                          on_message=self._from_zenoh, info_provider=self._info_provider)
        guard = IdGuard.attach(zlink, self)  # duplicate ids refused
        with self._lock:
            self._via, self._zlink = via, zlink
            self._guard = guard
            self._ups += 1
        log.info("thimble %d heard on %s: up on Zenoh", self.device_id, self.device_url)

    def _down(self, closing: bool = False) -> None:
        with self._lock:
            zlink, via = self._zlink, self._via
            self._zlink = self._via = None
            guard, self._guard = self._guard, None
        if guard is not None:  # duplicate ids
            guard.close()
            self.clash = None
            self._downs += 1 if zlink is not None and not closing else 0
        if zlink is not None:
            zlink.close()
            if closing:
                log.info("thimble %d withdrawn from Zenoh: bridge closing", self.device_id)
            else:
                log.warning("thimble %d silent for %.2f s: withdrawn from Zenoh",
                            self.device_id, self.silence_timeout)
        if via is not None:
            via.undeclare()

    # -- reading -------------------------------------------------------------------------
    def wrong_id_frames(self) -> int:
        """Frames from the device refused because they carry another device id (a
        ``--device-id`` that does not match the thimble: nothing is forwarded)."""
        dev = self._dev
        return self._wrong_ids + (0 if dev is None else self._wrong_id_count(dev))

    @staticmethod
    def _wrong_id_count(dev: Link) -> int:
        return int(dev.rejected_counts()[int(Reject.WRONG_DEVICE)])

    @property
    def up(self) -> bool:
        """True while the thimble is on Zenoh (heard from within ``silence_timeout``)."""
        return self._zlink is not None

    @property
    def info(self) -> Info | None:
        """The device's Info as last received over the wire."""
        return self._info

    def stats(self) -> BridgeStats:
        with self._lock:
            return BridgeStats(self._n_states, self._n_cmds, self._ups, self._downs,
                               self._reopens, self._zlink is not None, self._info is not None)

    def wait_up(self, timeout: float) -> bool:
        """Block until the Zenoh side is up or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        while not self.up:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        """Withdraw from Zenoh, then close the device link. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._down(closing=True)
        if self._dev is not None:
            self._dev.close()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
