"""The CAN link: protocol messages as short groups of classic 8-byte frames (pi_thimble.canmap).

Give it an open ``can.BusABC`` (shared, not shut down by the link) or a channel and a
python-can interface name (``"socketcan"``, ``"virtual"``, ...); then the link opens the bus with
a hardware filter that passes only this device's frames. A reader thread feeds frames to a
:class:`~pi_thimble.canmap.CanReassembler`. python-can is imported here only.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from pi_thimble.canmap import DEVICE_MASK, CanReassembler, device_filter, parse_id, to_frames
from pi_thimble.errors import LinkError
from pi_thimble.links.base import InfoProvider, Link, OnMessage, Role
from pi_thimble.protocol import Info, Message, ProtocolError, Reject

log = logging.getLogger(__name__)

_IFACE_NAMES = {"VirtualBus": "virtual", "SocketcanBus": "socketcan"}


class CanLink(Link):
    """A device- or host-role link over CAN.

    bus_or_channel: a ``can.BusABC`` or a channel name; interface: python-can interface when
    a channel is given; bitrate [bit/s] passed to the bus when given; send_timeout [s] per frame.
    """

    kind = "can"

    def __init__(
        self,
        bus_or_channel: Any,
        role: Role = "host",
        device_id: int = 0,
        on_message: OnMessage | None = None,
        info_provider: InfoProvider | None = None,
        interface: str = "socketcan",
        bitrate: int | None = None,
        send_timeout: float = 0.002,
        recv_timeout: float = 0.05,
    ) -> None:
        super().__init__(role, device_id, on_message, info_provider)
        try:
            import can
        except ImportError as e:
            raise LinkError("CanLink needs python-can: pip install 'pi-thimble[can]'") from e
        self._can = can
        self.send_timeout = send_timeout
        self._recv_timeout = recv_timeout
        if isinstance(bus_or_channel, can.BusABC):
            self._bus = bus_or_channel
            self._own = False
            cls = type(self._bus).__name__
            self.interface = _IFACE_NAMES.get(cls, cls)
            self.channel = str(
                getattr(self._bus, "channel_id", None)
                or getattr(self._bus, "channel", None)
                or self._bus.channel_info
            )
        else:
            self.interface, self.channel = interface, str(bus_or_channel)
            kw: dict[str, Any] = {"bitrate": bitrate} if bitrate else {}
            try:
                self._bus = can.Bus(
                    interface=interface, channel=bus_or_channel,
                    can_filters=[device_filter(device_id)], **kw,
                )
            except (can.CanError, OSError, ValueError, ImportError) as e:
                raise LinkError(f"CAN link {interface}/{bus_or_channel} could not open: {e}") from e
            self._own = True
        self._reasm = CanReassembler()
        self._info_tag = 0
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._rx_loop, name=f"can-rx {self.describe()}", daemon=True
        )
        self._thread.start()

    def _rx_loop(self) -> None:
        can = self._can
        while not self._stop.is_set():
            try:
                m = self._bus.recv(timeout=self._recv_timeout)
            except (can.CanError, OSError, ValueError) as e:
                if self._stop.is_set():
                    break
                log.debug("%s: recv failed: %s", self.describe(), e)
                self._stop.wait(0.05)
                continue
            if m is None or m.is_error_frame or m.is_remote_frame:
                continue
            if m.is_extended_id and (m.arbitration_id & DEVICE_MASK) != self.device_id:
                continue  # another thimble on a shared bus: not ours, not an error
            try:
                msg = self._reasm.feed(m.arbitration_id, bytes(m.data), m.is_extended_id)
            except ProtocolError as e:
                self._reject(e.reason)
                if e.reason is Reject.BAD_VERSION:
                    self._note_version(parse_id(m.arbitration_id).version)
                continue
            if msg is not None:
                self._deliver(msg)

    def _send(self, msg: Message) -> bool:
        can = self._can
        tag = None
        if isinstance(msg, Info):
            self._info_tag = (self._info_tag + 1) & 0xF
            tag = self._info_tag
        frames = to_frames(msg, tag=tag)
        try:
            with self._wlock:  # a group's frames go out back to back, in order
                for f in frames:
                    self._bus.send(
                        can.Message(
                            arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True
                        ),
                        timeout=self.send_timeout,
                    )
        except (can.CanError, OSError) as e:
            log.debug("%s: send dropped: %s", self.describe(), e)
            return False
        return True

    def describe(self) -> str:
        return f"can:{self.interface}/{self.channel}"

    def _close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._own:
            self._bus.shutdown()


__all__ = ["CanLink"]
