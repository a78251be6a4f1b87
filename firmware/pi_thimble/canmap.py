"""Mapping of protocol messages onto classic CAN frames (8 data bytes, 29-bit extended ids).

Arbitration id (29 bits)::

    bits 28..26  protocol version (2)
    bits 25..24  kind: 0 COMMAND, 1 INFO_REQUEST, 2 STATE, 3 INFO   (lower id wins: commands
                 pre-empt states on a busy bus)
    bits 23..20  group tag: seq & 0xF (Info: the sender's 4-bit counter)
    bits 19..16  frame index within the group, 0 first
    bits 15..0   device id

Every message is a short group of frames sent in index order, all with the same tag; every
frame carries exactly 8 data bytes, reserved bytes 0. A receiver (:class:`CanReassembler`)
takes the frames of one (device, kind) in index order and drops the group when a frame is
missing, repeated or from another tag (BAD_LENGTH). Fields travel fixed point where binary32
would waste bytes; the quanta are far below what the hardware resolves::

    COMMAND, 4 frames
      0: seq u32 | ttl u16 [ms] | mode u8 | reserved u8
      1: t_host f64 [s]
      2: alpha i16 [1e-4 rad] | beta i16 [1e-4 rad] | d u16 [1e-6 m] | force_target u16 [1e-3 N]
      3: epoch u32 | reserved u32
    INFO_REQUEST, 1 frame
      0: seq u32 | reserved u32
    STATE, 6 frames
      0: seq u32 | adc_raw i32
      1: t_device f64 [s]
      2: force f32 [N] | alpha i16 [1e-4 rad] | beta i16 [1e-4 rad]
      3: d u16 [1e-6 m] | pulse0 u16 [0.1 µs] | pulse1 u16 | pulse2 u16
      4: mode u8 | reason u8 | flags u8 | counter slot u8 | counter value u32
      5: force_target u16 [1e-3 N] | force_max u16 [1e-3 N] | epoch u32
    INFO, 13 frames: the message's canonical bytes (pi_thimble.protocol.encode), zero padded

A State carries one of its 14 counters per group (slot k: rejected[k] for k < 12, 12 the
watchdog trips, 13 the overruns; the sender uses slot = seq % 14), so a receiver holds the full
set after 14 consecutive states (0.14 s at 100 Hz); counters not yet seen read 0. Decoded
messages pass the same range checks as :func:`pi_thimble.protocol.decode`.
"""

from __future__ import annotations

import struct
from dataclasses import replace
from enum import IntEnum
from typing import Final, NamedTuple, TypeVar

from pi_thimble.protocol import (
    ANGLE_MAX,
    D_MAX,
    N_REJECT,
    PROTOCOL_VERSION,
    SIZE,
    Command,
    CommandMode,
    Info,
    InfoRequest,
    Message,
    Mode,
    ModeReason,
    ProtocolError,
    Reject,
    State,
    StateFlags,
    decode,
    encode,
    f32,
    validate,
)

DATA_BYTES: Final[int] = 8
ID_MASK: Final[int] = 0x1FFF_FFFF
DEVICE_MASK: Final[int] = 0xFFFF
N_COUNTERS: Final[int] = N_REJECT + 2  # rejected[...], watchdog_trips, overruns

ANGLE_Q: Final[float] = 1e-4  # [rad] per count
D_Q: Final[float] = 1e-6  # [m] per count
FORCE_TARGET_Q: Final[float] = 1e-3  # [N] per count
TTL_Q: Final[float] = 1e-3  # [s] per count
PULSE_Q: Final[float] = 0.1  # [µs] per count


class CanKind(IntEnum):
    """Kind code in bits 25..24 of the arbitration id."""

    COMMAND = 0
    INFO_REQUEST = 1
    STATE = 2
    INFO = 3


KIND_OF: Final[dict[type, CanKind]] = {
    Command: CanKind.COMMAND,
    InfoRequest: CanKind.INFO_REQUEST,
    State: CanKind.STATE,
    Info: CanKind.INFO,
}
GROUP_FRAMES: Final[dict[CanKind, int]] = {
    CanKind.COMMAND: 4,
    CanKind.INFO_REQUEST: 1,
    CanKind.STATE: 6,
    CanKind.INFO: -(-SIZE[Info] // DATA_BYTES),
}

_CMD0 = struct.Struct("<IHBB")
_F64 = struct.Struct("<d")
_CMD2 = struct.Struct("<hhHH")
_REQ0 = struct.Struct("<II")
_ST0 = struct.Struct("<Ii")
_ST2 = struct.Struct("<fhh")
_ST3 = struct.Struct("<HHHH")
_ST4 = struct.Struct("<BBBBI")
_ST5 = struct.Struct("<HHI")


class CanFrame(NamedTuple):
    """One classic CAN frame: 29-bit extended arbitration id and 8 data bytes."""

    arbitration_id: int
    data: bytes


def make_id(kind: CanKind, tag: int, index: int, device_id: int) -> int:
    """The 29-bit arbitration id of frame ``index`` of a ``kind`` group."""
    return (
        (PROTOCOL_VERSION & 0x7) << 26
        | (int(kind) & 0x3) << 24
        | (tag & 0xF) << 20
        | (index & 0xF) << 16
        | (device_id & DEVICE_MASK)
    )


class CanId(NamedTuple):
    """Fields of an arbitration id."""

    version: int
    kind: CanKind
    tag: int
    index: int  # type: ignore[assignment]  # shadows tuple.index; a public field of parse_id
    device_id: int


def parse_id(arbitration_id: int) -> CanId:
    """Split an arbitration id into its fields (no validation beyond the bit widths)."""
    a = arbitration_id & ID_MASK
    return CanId(
        version=a >> 26 & 0x7,
        kind=CanKind(a >> 24 & 0x3),
        tag=a >> 20 & 0xF,
        index=a >> 16 & 0xF,
        device_id=a & DEVICE_MASK,
    )


def device_filter(device_id: int) -> dict:
    """A python-can filter that passes one device's frames, of every protocol version (a frame
    of another version is then counted BAD_VERSION and named, not dropped unseen)."""
    return {
        "can_id": make_id(CanKind.COMMAND, 0, 0, device_id),
        "can_mask": DEVICE_MASK,
        "extended": True,
    }


def _q(name: str, x: float, q: float, lo: int, hi: int, limit: float | None = None) -> int:
    """Fixed-point count of ``x`` in quanta ``q``; kept within ±limit after rounding."""
    n = round(x / q)
    if limit is not None:  # e.g. round(pi / 1e-4) * 1e-4 > pi: step back inside the bound
        while f32(n * q) > limit:
            n -= 1
        while f32(n * q) < -limit:
            n += 1
    if not lo <= n <= hi:  # unreachable for validated messages; kept as a guard
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r} does not fit the CAN field")
    return n


def to_frames(msg: Message, *, tag: int | None = None, slot: int | None = None) -> list[CanFrame]:
    """The frames of one message, in sending order.

    tag: group tag for Info (others use seq & 0xF); slot: which State counter to carry
    (default seq % 13). Raises ProtocolError for a message the protocol does not allow.
    """
    validate(msg)
    kind = KIND_OF[type(msg)]
    dev = msg.device_id
    if isinstance(msg, Command):
        t = msg.seq & 0xF
        ttl_ms = max(1, _q("ttl", msg.ttl, TTL_Q, 0, 0xFFFF))
        datas = [
            _CMD0.pack(msg.seq, ttl_ms, int(msg.mode), 0),
            _F64.pack(msg.t_host),
            _CMD2.pack(
                _q("alpha", msg.alpha, ANGLE_Q, -32768, 32767, ANGLE_MAX),
                _q("beta", msg.beta, ANGLE_Q, -32768, 32767, ANGLE_MAX),
                _q("d", msg.d, D_Q, 0, 0xFFFF, D_MAX),
                _q("force_target", msg.force_target, FORCE_TARGET_Q, 0, 0xFFFF),
            ),
            _REQ0.pack(msg.epoch, 0),
        ]
    elif isinstance(msg, InfoRequest):
        t = msg.seq & 0xF
        datas = [_REQ0.pack(msg.seq, 0)]
    elif isinstance(msg, State):
        t = msg.seq & 0xF
        k = msg.seq % N_COUNTERS if slot is None else slot
        if not 0 <= k < N_COUNTERS:
            raise ProtocolError(Reject.OUT_OF_RANGE, f"slot={k}; allowed [0, {N_COUNTERS})")
        counters = (*msg.rejected, msg.watchdog_trips, msg.overruns)
        p = msg.pulses_us
        datas = [
            _ST0.pack(msg.seq, msg.adc_raw),
            _F64.pack(msg.t_device),
            _ST2.pack(
                msg.force,
                _q("alpha", msg.alpha, ANGLE_Q, -32768, 32767, ANGLE_MAX),
                _q("beta", msg.beta, ANGLE_Q, -32768, 32767, ANGLE_MAX),
            ),
            _ST3.pack(
                _q("d", msg.d, D_Q, 0, 0xFFFF, D_MAX),
                *(_q(f"pulses_us[{i}]", p[i], PULSE_Q, 0, 0xFFFF) for i in range(3)),
            ),
            _ST4.pack(int(msg.mode), int(msg.reason), int(msg.flags), k, counters[k]),
            _ST5.pack(_q("force_target", msg.force_target, FORCE_TARGET_Q, 0, 0xFFFF),
                      _q("force_max", msg.force_max, FORCE_TARGET_Q, 0, 0xFFFF), msg.epoch),
        ]
    else:
        t = 0 if tag is None else tag & 0xF
        raw = encode(msg)
        raw += bytes(-len(raw) % DATA_BYTES)
        datas = [raw[i : i + DATA_BYTES] for i in range(0, len(raw), DATA_BYTES)]
    return [CanFrame(make_id(kind, t, i, dev), d) for i, d in enumerate(datas)]


class _Group:
    __slots__ = ("tag", "chunks")

    def __init__(self, tag: int) -> None:
        self.tag = tag
        self.chunks: list[bytes] = []


class CanReassembler:
    """Rebuilds messages from CAN frames of any number of devices.

    ``feed`` returns a message when a frame completes its group, None while a group is in
    progress, and raises :class:`ProtocolError` (only) for a frame that is not part of a valid
    group. Memory is bounded: at most ``max_groups`` partial groups and ``max_devices`` State
    counter tables are kept (oldest dropped first).
    """

    def __init__(self, max_groups: int = 64, max_devices: int = 256) -> None:
        self.max_groups = max_groups
        self.max_devices = max_devices
        self._groups: dict[tuple[int, CanKind], _Group] = {}
        self._counters: dict[int, list[int]] = {}

    def reset(self) -> None:
        """Forget partial groups and counter tables."""
        self._groups.clear()
        self._counters.clear()

    def feed(self, arbitration_id: int, data: bytes, is_extended_id: bool = True) -> Message | None:
        """Take one received frame; return the message it completes, if any."""
        if not is_extended_id:
            raise ProtocolError(Reject.BAD_TYPE, f"standard 11-bit id {arbitration_id:#x}")
        if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= ID_MASK:
            raise ProtocolError(Reject.BAD_TYPE, f"arbitration id {arbitration_id!r}")
        try:
            data = bytes(data)
        except (TypeError, ValueError):
            raise ProtocolError(Reject.BAD_LENGTH, f"data {type(data).__name__}") from None
        cid = parse_id(arbitration_id)
        if cid.version != PROTOCOL_VERSION:
            raise ProtocolError(
                Reject.BAD_VERSION, f"CAN id version {cid.version}; expected {PROTOCOL_VERSION}"
            )
        if len(data) != DATA_BYTES:
            raise ProtocolError(Reject.BAD_LENGTH, f"CAN frame of {len(data)} bytes; need 8")
        n = GROUP_FRAMES[cid.kind]
        if cid.index >= n:
            raise ProtocolError(
                Reject.BAD_LENGTH, f"{cid.kind.name} frame index {cid.index}; group has {n}"
            )
        key = (cid.device_id, cid.kind)
        pending: ProtocolError | None = None
        if cid.index == 0:
            old = self._groups.pop(key, None)
            if old is not None:
                pending = ProtocolError(
                    Reject.BAD_LENGTH,
                    f"{cid.kind.name} group tag {old.tag} of device {cid.device_id} truncated "
                    f"after {len(old.chunks)}/{n} frames",
                )
            g = _Group(cid.tag)
            if n > 1:
                self._groups[key] = g
                while len(self._groups) > self.max_groups:
                    self._groups.pop(next(iter(self._groups)))
        else:
            found = self._groups.get(key)
            if found is None:
                raise ProtocolError(
                    Reject.BAD_LENGTH,
                    f"{cid.kind.name} frame {cid.index} of device {cid.device_id} "
                    "without its group start",
                )
            g = found
            if g.tag != cid.tag or len(g.chunks) != cid.index:
                del self._groups[key]
                raise ProtocolError(
                    Reject.BAD_LENGTH,
                    f"{cid.kind.name} frame {cid.index} tag {cid.tag} of device "
                    f"{cid.device_id}; expected frame {len(g.chunks)} tag {g.tag}",
                )
        g.chunks.append(data)
        if pending is not None:
            raise pending
        if len(g.chunks) < n:
            return None
        self._groups.pop(key, None)
        return self._build(cid, g.chunks)

    def _build(self, cid: CanId, chunks: list[bytes]) -> Message:
        dev, kind = cid.device_id, cid.kind
        if kind is CanKind.COMMAND:
            seq, ttl_ms, mode, res = _CMD0.unpack(chunks[0])
            (t_host,) = _F64.unpack(chunks[1])
            a, b, d, ft = _CMD2.unpack(chunks[2])
            epoch, res3 = _REQ0.unpack(chunks[3])
            self._check_tag(cid, seq)
            _reserved(res)
            _reserved(res3)
            msg: Message = Command(
                device_id=dev, seq=seq, t_host=t_host, alpha=a * ANGLE_Q, beta=b * ANGLE_Q,
                d=d * D_Q, ttl=ttl_ms * TTL_Q, mode=_enum(CommandMode, "mode", mode),
                force_target=ft * FORCE_TARGET_Q, epoch=epoch,
            )
        elif kind is CanKind.INFO_REQUEST:
            seq, res = _REQ0.unpack(chunks[0])
            self._check_tag(cid, seq)
            _reserved(res)
            msg = InfoRequest(device_id=dev, seq=seq)
        elif kind is CanKind.STATE:
            seq, adc = _ST0.unpack(chunks[0])
            (t_dev,) = _F64.unpack(chunks[1])
            force, a, b = _ST2.unpack(chunks[2])
            d, p0, p1, p2 = _ST3.unpack(chunks[3])
            mode, reason, flags, slot, value = _ST4.unpack(chunks[4])
            ft, fmax, epoch = _ST5.unpack(chunks[5])
            self._check_tag(cid, seq)
            if slot >= N_COUNTERS:
                raise ProtocolError(
                    Reject.OUT_OF_RANGE, f"counter slot={slot}; allowed [0, {N_COUNTERS})"
                )
            known = int(sum(StateFlags))
            if flags & ~known:
                raise ProtocolError(Reject.OUT_OF_RANGE, f"flags={flags:#x}; allowed {known:#x}")
            msg = State(
                device_id=dev, seq=seq, t_device=t_dev, force=force, adc_raw=adc,
                alpha=a * ANGLE_Q, beta=b * ANGLE_Q, d=d * D_Q,
                pulses_us=(p0 * PULSE_Q, p1 * PULSE_Q, p2 * PULSE_Q),
                mode=_enum(Mode, "mode", mode), reason=_enum(ModeReason, "reason", reason),
                flags=StateFlags(flags), force_target=ft * FORCE_TARGET_Q,
                force_max=fmax * FORCE_TARGET_Q, epoch=epoch,
            )
            validate(msg)  # before the counter table is touched
            table = self._counters.pop(dev, None) or [0] * N_COUNTERS
            table[slot] = value
            self._counters[dev] = table  # re-inserted: most recently used last
            while len(self._counters) > self.max_devices:
                self._counters.pop(next(iter(self._counters)))
            msg = replace(
                msg, rejected=tuple(table[:N_REJECT]), watchdog_trips=table[N_REJECT],
                overruns=table[N_REJECT + 1],
            )
        else:
            raw = b"".join(chunks)
            size = SIZE[Info]
            if any(raw[size:]):
                raise ProtocolError(Reject.OUT_OF_RANGE, "INFO padding bytes must be 0")
            msg = decode(raw[:size])
            if not isinstance(msg, Info):
                raise ProtocolError(Reject.BAD_TYPE, f"INFO group holds a {type(msg).__name__}")
            if msg.device_id != dev:
                raise ProtocolError(
                    Reject.WRONG_DEVICE, f"INFO for device {msg.device_id} in a frame of {dev}"
                )
        validate(msg)
        return msg

    @staticmethod
    def _check_tag(cid: CanId, seq: int) -> None:
        if seq & 0xF != cid.tag:
            raise ProtocolError(
                Reject.BAD_CRC, f"{cid.kind.name} seq {seq} does not match group tag {cid.tag}"
            )


def _reserved(x: int) -> None:
    if x != 0:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"reserved={x}; must be 0")


_E = TypeVar("_E", bound=IntEnum)


def _enum(enum: type[_E], name: str, x: int) -> _E:
    try:
        return enum(x)
    except ValueError:
        allowed = [int(m) for m in enum]
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x}; allowed {allowed}") from None


__all__ = [
    "ANGLE_Q", "CanFrame", "CanId", "CanKind", "CanReassembler", "DATA_BYTES", "D_Q",
    "FORCE_TARGET_Q", "GROUP_FRAMES", "KIND_OF", "N_COUNTERS", "PULSE_Q", "TTL_Q",
    "device_filter", "make_id", "parse_id", "to_frames",
]
