"""The serial link: protocol messages in COBS + CRC-16 frames (pi_thimble.framing) on a byte port.

The port opens through ``serial.serial_for_url``, so a device path (``/dev/ttyUSB0``, a pty
slave ``/dev/pts/N``) and pyserial URLs (``loop://``, ``socket://host:port``) all work. A
reader thread feeds whatever arrives to a :class:`~pi_thimble.framing.Deframer`; a garbled or
truncated frame is counted (BAD_CRC / BAD_LENGTH) and the next frame is received normally.
pyserial is imported here only, when a SerialLink is made.

Bandwidth: a State frame is 115 bytes on the wire, a Command 47; at 100 Hz the states alone
need about 115 kbit/s (10 bits per byte), so the default is 1 Mbaud (USB-serial adapters and
the Pi's PL011 UART both do it); 115200 baud is too slow for 100 Hz.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
from typing import Any

from pi_thimble.errors import LinkError
from pi_thimble.framing import Deframer, frame
from pi_thimble.links.base import InfoProvider, Link, OnMessage, Role
from pi_thimble.protocol import Message, ProtocolError, encode

log = logging.getLogger(__name__)

DEFAULT_BAUD = 1_000_000


class SerialLink(Link):
    """A device- or host-role link over a serial port or pyserial URL.

    url: device path or pyserial URL; baud [bit/s]; write_timeout [s]: the longest a send may
    wait for room in the port's buffer before the frame is dropped; read_timeout [s]: how
    often the reader thread checks for close.
    """

    kind = "serial"

    def __init__(
        self,
        url: str,
        role: Role = "host",
        device_id: int = 0,
        baud: int = DEFAULT_BAUD,
        on_message: OnMessage | None = None,
        info_provider: InfoProvider | None = None,
        write_timeout: float = 0.005,
        read_timeout: float = 0.05,
    ) -> None:
        super().__init__(role, device_id, on_message, info_provider)
        try:
            import serial
        except ImportError as e:
            raise LinkError("SerialLink needs pyserial: pip install 'pi-thimble[serial]'") from e
        self._serial_mod = serial
        self.url = url
        try:
            self._port: Any = serial.serial_for_url(
                url, baudrate=baud, timeout=read_timeout, write_timeout=write_timeout
            )
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"serial link {url!r} could not open: {e}") from e
        self._write_timeout = write_timeout
        self._deframer = Deframer()
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._rx_loop, name=f"serial-rx {url}", daemon=True
        )
        self._thread.start()

    def _rx_loop(self) -> None:
        serial = self._serial_mod
        while not self._stop.is_set():
            try:
                n = self._port.in_waiting
                data = self._port.read(n if n > 0 else 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                if self._stop.is_set():
                    break
                log.debug("%s: read failed: %s", self.describe(), e)
                time.sleep(0.05)  # the other end went away; do not spin
                continue
            if not data:
                continue
            for item in self._deframer.feed(data):
                if isinstance(item, ProtocolError):
                    self._reject(item.reason)
                else:
                    self._on_bytes(item)

    def _send(self, msg: Message) -> bool:
        data = frame(encode(msg))
        serial = self._serial_mod
        try:
            with self._wlock:
                fd = getattr(self._port, "fd", None)
                if isinstance(fd, int):
                    return self._write_fd(fd, data)
                n = self._port.write(data)  # URL handlers (loop://, socket://)
        except (serial.SerialTimeoutException, serial.SerialException, OSError) as e:
            log.debug("%s: write dropped: %s", self.describe(), e)
            return False
        return n is None or n == len(data)

    def _write_fd(self, fd: int, data: bytes) -> bool:
        """Write a whole frame to a (non-blocking) tty fd within ``write_timeout``.

        pyserial's own write checks its timeout after a complete write, so a thread preempted
        for longer than the timeout reported a frame as dropped that had gone out. Here the
        outcome is what the kernel took: True once every byte is written; False if the port
        stays full past the deadline (the rest of the frame is dropped, and the receiver's
        deframer resynchronises on the next delimiter).
        """
        view = memoryview(data)
        deadline = time.monotonic() + self._write_timeout
        while True:
            try:
                view = view[os.write(fd, view):]
            except BlockingIOError:
                pass
            if not view:
                return True
            left = deadline - time.monotonic()
            if left <= 0.0:
                log.debug("%s: write dropped: port full for %.3f s", self.describe(),
                          self._write_timeout)
                return False
            select.select([], [fd], [], left)

    def describe(self) -> str:
        return f"serial:{self.url}"

    def _close(self) -> None:
        self._stop.set()
        try:
            self._port.cancel_read()
        except Exception as exc:  # noqa: BLE001 - closing: a port that cannot cancel is closed anyway
            log.debug("%s: cancel_read failed: %s", self.describe(), exc)
        self._thread.join(timeout=2.0)
        self._port.close()


__all__ = ["DEFAULT_BAUD", "SerialLink"]
