"""A thimble client written from docs/protocol.md alone: plain ``struct``, no project module.

It is the project's own "stranger": everything here comes from the page (the header table,
the version 2 layouts, the epoch, the key expressions), so when it commands a real device
the page is complete enough to write a working client from. The hostile HIL tests use it to
pack their frames (and version 1 frames, for the old-version peer) and to read the device's
States.
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

HDR = struct.Struct("<2sBBH")  # magic "PT", version, type, payload length
VERSION = 2
#: 40 bytes: id, mode, 0, seq, t_host, α, β, d, ttl, F, epoch
COMMAND = struct.Struct("<HBBIdfffffI")
STATE = struct.Struct("<HBBIdfifff3fHH12IIIffI")  # 120 bytes
INFO_REQUEST = struct.Struct("<HHI")  # 8 bytes: id, 0, seq
INFO = struct.Struct("<HBB16s16sIff5f5fI")  # 92 bytes
#: version 1 (the previous release): Command 42 bytes, InfoRequest 14
COMMAND_V1 = struct.Struct("<HBBIdfffff")

T_COMMAND, T_STATE, T_INFO_REQUEST, T_INFO = 1, 2, 3, 4
MODES = ("INIT", "ACTIVE", "SAFE", "FAULT")
REASONS = ("NONE", "STARTUP", "WATCHDOG", "FORCE_CAP", "BUS_ERROR", "ADC_OPEN_CIRCUIT",
           "SERVO_FAULT", "SHUTDOWN", "CONFIG", "HOST_REQUEST")
REJECTS = ("BAD_MAGIC", "BAD_VERSION", "BAD_TYPE", "BAD_LENGTH", "BAD_CRC", "NOT_FINITE",
           "OUT_OF_RANGE", "WRONG_DEVICE", "STALE", "DUPLICATE", "EXPIRED", "WRONG_EPOCH")


def frame(mtype: int, body: bytes, version: int = VERSION) -> bytes:
    return HDR.pack(b"PT", version, mtype, len(body)) + body


def command(dev: int, seq: int, *, epoch: int, t_host: float | None = None,
            alpha: float = 0.0, beta: float = 0.0, d: float = 0.0, ttl: float = 0.1,
            force: bool = False, force_target: float = 0.0) -> bytes:
    """A version 2 Command (46 bytes); ``t_host`` defaults to this machine's monotonic now."""
    t = time.monotonic() if t_host is None else t_host
    return frame(T_COMMAND, COMMAND.pack(dev, 1 if force else 0, 0, seq % (1 << 32), t, alpha,
                                         beta, d, ttl, force_target, epoch))


def command_v1(dev: int, seq: int, *, alpha: float = 0.0, d: float = 0.0,
               ttl: float = 0.1) -> bytes:
    """A version 1 Command (42 bytes, no epoch): what an old host sends."""
    return frame(T_COMMAND, COMMAND_V1.pack(dev, 0, 0, seq, time.monotonic(), alpha, 0.0, d,
                                            ttl, 0.0), version=1)


def info_request(dev: int, seq: int, version: int = VERSION) -> bytes:
    return frame(T_INFO_REQUEST, INFO_REQUEST.pack(dev, 0, seq), version=version)


@dataclass(frozen=True)
class StateView:
    """The fields of a State this client uses."""

    device_id: int
    mode: str
    reason: str
    seq: int
    t_device: float
    alpha: float
    d: float
    pulses_us: tuple[float, float, float]
    rejected: dict[str, int]
    watchdog_trips: int
    epoch: int


def parse_state(buf: bytes) -> StateView | None:
    """A version 2 State, or None for anything else."""
    if len(buf) != HDR.size + STATE.size:
        return None
    magic, version, mtype, length = HDR.unpack_from(buf)
    if (magic, version, mtype, length) != (b"PT", VERSION, T_STATE, STATE.size):
        return None
    v = STATE.unpack_from(buf, HDR.size)
    return StateView(device_id=v[0], mode=MODES[v[1]], reason=REASONS[v[2]], seq=v[3],
                     t_device=v[4], alpha=v[7], d=v[9], pulses_us=(v[10], v[11], v[12]),
                     rejected=dict(zip(REJECTS, v[15:27], strict=True)), watchdog_trips=v[27],
                     epoch=v[31])


def parse_info(buf: bytes) -> dict[str, Any] | None:
    """A version 2 Info as a dict (name, protocol_version, watchdog_s, epoch), or None."""
    if len(buf) != HDR.size + INFO.size or buf[:4] != b"PT" + bytes([VERSION, T_INFO]):
        return None
    v = INFO.unpack_from(buf, HDR.size)
    return {"device_id": v[0], "protocol_version": v[1], "name": v[3].rstrip(b"\0").decode(),
            "rate_hz": v[6], "watchdog_s": v[7], "epoch": v[18]}


class Peer:
    """A Zenoh session (any config: plain TCP, or a certificate of its own) on one thimble's
    keys: it records every State that arrives, puts raw bytes on ``cmd`` and queries ``info``.
    """

    def __init__(self, conf: Any, prefix: str, dev: int, *, capture_commands: bool = False
                 ) -> None:
        import zenoh

        self.prefix, self.dev = prefix, dev
        self.key = f"{prefix}/thimble/{dev}"
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.states: list[tuple[float, StateView]] = []
        self.commands: list[bytes] = []  #: other senders' frames seen on ``cmd``
        self._subs = [self.session.declare_subscriber(f"{self.key}/state", self._on_state)]
        if capture_commands:
            self._subs.append(self.session.declare_subscriber(f"{self.key}/cmd", self._on_cmd))
        self._pub = self.session.declare_publisher(f"{self.key}/cmd")

    def _on_state(self, sample: Any) -> None:
        st = parse_state(sample.payload.to_bytes())
        if st is not None:
            with self.lock:
                self.states.append((time.monotonic(), st))

    def _on_cmd(self, sample: Any) -> None:
        with self.lock:
            self.commands.append(sample.payload.to_bytes())

    def latest(self) -> StateView | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def since(self, t: float) -> list[StateView]:
        with self.lock:
            return [s for ts, s in self.states if ts >= t]

    @property
    def epoch(self) -> int:
        st = self.latest()
        return 0 if st is None else st.epoch

    def alive(self, timeout: float = 0.5) -> bool:
        """Whether the thimble's liveliness token is seen from this session."""
        return any(True for _ in self.session.liveliness().get(f"{self.key}/alive",
                                                                 timeout=timeout))

    def wait_connected(self, timeout: float = 20.0) -> StateView:
        """Until the token is seen and a State arrived (the session is connected): the State."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.latest()
            if st is not None and self.alive():
                return st
            if time.monotonic() > deadline:
                raise AssertionError(f"peer not connected to thimble {self.dev}: state {st}")
            time.sleep(0.02)

    def wait_state(self, pred: Any, timeout: float = 10.0, since: float = 0.0) -> StateView:
        deadline = time.monotonic() + timeout
        while True:
            for s in self.since(since):
                if pred(s):
                    return s
            if time.monotonic() > deadline:
                raise AssertionError(f"no matching State within {timeout} s; last "
                                     f"{self.latest()}")
            time.sleep(0.01)

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def query(self, payload: bytes | None, timeout: float = 2.0) -> list[tuple[bool, bytes]]:
        """An info query: (ok, payload or error text) per reply."""
        out = []
        kw = {} if payload is None else {"payload": payload}
        for r in self.session.get(f"{self.key}/info", timeout=timeout, **kw):
            if r.ok is not None:
                out.append((True, r.ok.payload.to_bytes()))
            else:
                out.append((False, r.err.payload.to_bytes()))
        return out

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._pub.undeclare()
        self.session.close()
