"""The thimble wire protocol, version 2: messages, binary layouts, encode and decode.

This module is the one definition of what travels between a host and a thimble device, on every
link (Zenoh payloads, serial frames, and — through :mod:`pi_thimble.canmap` — CAN frames).
The layouts are documented field by field, with golden vectors, in ``docs/protocol.md``.

Every message is a fixed little-endian layout behind a 6-byte header::

    offset 0  magic     2 bytes  b"PT" (0x50 0x54)
    offset 2  version   u8       PROTOCOL_VERSION (2)
    offset 3  type      u8       MsgType
    offset 4  length    u16      payload length in bytes (fixed per type)
    offset 6  payload

:func:`decode` checks, in this order: a buffer shorter than the header (``BAD_LENGTH``,
whatever its first bytes), magic (``BAD_MAGIC``), version (``BAD_VERSION``), type
(``BAD_TYPE``), the length field and the buffer's size (``BAD_LENGTH``), non-zero reserved
bytes, unknown enum values and flag bits, bad text (``OUT_OF_RANGE``), finiteness of every
float (``NOT_FINITE``), then the protocol's ranges (``OUT_OF_RANGE``: physically impossible
values). It raises :class:`ProtocolError` and nothing else. A buffer that decodes
re-encodes to the same bytes.

Floats other than timestamps travel as IEEE-754 binary32, so a decoded value is the
binary32 rounding of what was sent; range limits are compared after the same rounding.
Timestamps are binary64 seconds of the sender's monotonic clock.

Version 2 added the device *epoch* (a random u32 the device draws at every start and after
every idle spell; in every State and Info, echoed by every Command, so that a frame recorded in
another session of the device is refused, ``WRONG_EPOCH``) and that reject reason. The header
and the start of every payload keep their place in every version (magic, version, type,
length; ``device_id`` at offset 6; Info's ``protocol_version`` at offset 8), so a receiver
names a peer of another version (``BAD_VERSION``, :func:`frame_version`) whatever its layout.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, Final, TypeVar

from pi_thimble.errors import ThimbleError

PROTOCOL_VERSION: Final[int] = 2
MAGIC: Final[bytes] = b"PT"


class MsgType(IntEnum):
    """Message type codes (header byte 3)."""

    COMMAND = 1
    STATE = 2
    INFO_REQUEST = 3
    INFO = 4


class Mode(IntEnum):
    """Device mode reported in every State."""

    INIT = 0
    ACTIVE = 1
    SAFE = 2
    FAULT = 3


class ModeReason(IntEnum):
    """Why the device is in its current mode."""

    NONE = 0
    STARTUP = 1
    WATCHDOG = 2
    FORCE_CAP = 3
    BUS_ERROR = 4
    ADC_OPEN_CIRCUIT = 5
    SERVO_FAULT = 6
    SHUTDOWN = 7
    CONFIG = 8
    HOST_REQUEST = 9


class Reject(IntEnum):
    """Why a message was rejected; indexes the State's ``rejected`` counters.

    BAD_MAGIC … OUT_OF_RANGE are found by decoders (and framers); WRONG_DEVICE … WRONG_EPOCH
    by links and by the device's command acceptance.
    """

    BAD_MAGIC = 0
    BAD_VERSION = 1
    BAD_TYPE = 2
    BAD_LENGTH = 3
    BAD_CRC = 4
    NOT_FINITE = 5
    OUT_OF_RANGE = 6
    WRONG_DEVICE = 7
    STALE = 8
    DUPLICATE = 9
    EXPIRED = 10
    WRONG_EPOCH = 11


N_REJECT: Final[int] = len(Reject)


class StateFlags(IntFlag):
    """Condition bits in a State."""

    SATURATED = 1
    FORCE_CAP_HIT = 2
    FEEDBACK_STALE = 4
    CALIBRATED = 8


class CommandMode(IntEnum):
    """What a Command asks for: a platform pose, or a finger force set point."""

    POSE = 0
    FORCE = 1  # force_target [N] is the set point; alpha, beta still give the tilt


class ProtocolError(ThimbleError):
    """A message could not be decoded (or encoded); ``reason`` says why, ``detail`` where."""

    def __init__(self, reason: Reject, detail: str) -> None:
        super().__init__(f"{reason.name}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self):  # keep picklable across processes
        return (type(self), (self.reason, self.detail))


# ----------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Command:
    """Host → device set point.

    device_id: u16; seq: u32 per-sender sequence; t_host [s] host monotonic time at send;
    alpha, beta [rad] platform roll and pitch; d [m] platform displacement towards the pad;
    ttl [s] how long after arrival the command may be applied; mode: POSE or FORCE;
    force_target [N] finger force set point (FORCE mode only); epoch: the device epoch the
    sender read from the device's latest State (or Info), u32.
    """

    device_id: int
    seq: int
    t_host: float
    alpha: float
    beta: float
    d: float
    ttl: float
    mode: CommandMode = CommandMode.POSE
    force_target: float = 0.0
    epoch: int = 0


@dataclass(frozen=True)
class State:
    """Device → host report, one per device loop period.

    force [N] measured finger force; adc_raw: raw ADC counts behind it; alpha, beta [rad], d [m]
    applied platform pose; pulses_us [µs] the three servo pulses; rejected: counts by
    :class:`Reject` (length N_REJECT); watchdog_trips, overruns: counters since start;
    force_target [N] the force set point the device regulates now (FORCE mode; 0 in POSE mode
    and while not ACTIVE); force_max [N] the largest force it can render now (its renderable
    range is [calibration.break_force, force_max]; 0 while it senses no finger); epoch: the
    device's current epoch (u32, never 0 from a device), which commands must echo.
    """

    device_id: int
    seq: int
    t_device: float
    force: float
    adc_raw: int
    alpha: float
    beta: float
    d: float
    pulses_us: tuple[float, float, float]
    mode: Mode
    reason: ModeReason
    rejected: tuple[int, ...] = (0,) * N_REJECT
    watchdog_trips: int = 0
    overruns: int = 0
    flags: StateFlags = StateFlags(0)
    force_target: float = 0.0
    force_max: float = 0.0
    epoch: int = 0


@dataclass(frozen=True)
class InfoRequest:
    """Host → device: please send your Info."""

    device_id: int
    seq: int


@dataclass(frozen=True)
class Calibration:
    """FSR calibration carried in Info.

    a [N], n [-]: force law F = a · (G / 1 µS)^n above the break force, with G the FSR
    conductance; break_force [N] below which the FSR reads open; r_m [Ω] divider resistor;
    v_supply [V] divider supply voltage.
    """

    a: float
    n: float
    break_force: float
    r_m: float
    v_supply: float


@dataclass(frozen=True)
class Limits:
    """Device limits in Info: tilt_max [rad], d_max [m], force_cap [N], pulse bounds [µs]."""

    tilt_max: float
    d_max: float
    force_cap: float
    pulse_min_us: float
    pulse_max_us: float


@dataclass(frozen=True)
class Info:
    """Device → host, on request: identity, versions, calibration, limits, geometry hash.

    name, firmware_version: at most 16 bytes of UTF-8 each, no NUL; geometry_hash: u32 of the
    platform geometry; rate_hz [Hz] device loop rate; watchdog_s [s] command watchdog time;
    epoch: the device's epoch when it answered (u32; the States carry the current one).
    """

    device_id: int
    name: str
    firmware_version: str
    protocol_version: int
    calibration: Calibration
    limits: Limits
    geometry_hash: int
    rate_hz: float
    watchdog_s: float
    epoch: int = 0


Message = Command | State | InfoRequest | Info

# ----------------------------------------------------------------------------- layouts

HEADER: Final = struct.Struct("<2sBBH")
# device_id, mode, reserved(0), seq, t_host, alpha, beta, d, ttl, force_target, epoch
COMMAND_LAYOUT: Final = struct.Struct("<HBBIdfffffI")
# device_id, mode, reason, seq, t_device, force, adc_raw, alpha, beta, d, p0, p1, p2,
# flags, reserved(0), rejected[12], watchdog_trips, overruns, force_target, force_max, epoch
STATE_LAYOUT: Final = struct.Struct(f"<HBBIdfifff3fHH{N_REJECT}IIIffI")
# device_id, reserved(0), seq
INFO_REQUEST_LAYOUT: Final = struct.Struct("<HHI")
# device_id, protocol_version, reserved(0), name, firmware_version, geometry_hash, rate_hz,
# watchdog_s, a, n, break_force, r_m, v_supply, tilt_max, d_max, force_cap, pulse_min, pulse_max,
# epoch
INFO_LAYOUT: Final = struct.Struct("<HBB16s16sIff5f5fI")

LAYOUTS: Final[dict[MsgType, struct.Struct]] = {
    MsgType.COMMAND: COMMAND_LAYOUT,
    MsgType.STATE: STATE_LAYOUT,
    MsgType.INFO_REQUEST: INFO_REQUEST_LAYOUT,
    MsgType.INFO: INFO_LAYOUT,
}
TYPE_OF: Final[dict[type, MsgType]] = {
    Command: MsgType.COMMAND,
    State: MsgType.STATE,
    InfoRequest: MsgType.INFO_REQUEST,
    Info: MsgType.INFO,
}
SIZE: Final[dict[type, int]] = {cls: HEADER.size + LAYOUTS[t].size for cls, t in TYPE_OF.items()}
MAX_SIZE: Final[int] = max(SIZE.values())
NAME_BYTES: Final[int] = 16

# ----------------------------------------------------------------------------- ranges

_F32 = struct.Struct("<f")
F32_MAX: Final[float] = 3.4028234663852886e38


def f32(x: float) -> float:
    """The binary32 rounding of ``x`` (as sent on the wire)."""
    return _F32.unpack(_F32.pack(x))[0]


# Protocol ranges: physically impossible values are rejected here; the device's own, tighter
# limits live in pi_thimble.limits. Bounds are binary32-rounded so that encode → decode of a
# value at a bound is accepted.
U16_MAX: Final[int] = 0xFFFF
U32_MAX: Final[int] = 0xFFFF_FFFF
ANGLE_MAX: Final[float] = f32(math.pi)  # [rad]
D_MAX: Final[float] = f32(0.05)  # [m]
TTL_MAX: Final[float] = 10.0  # [s]
FORCE_MAX: Final[float] = 100.0  # [N] |measured force|
FORCE_TARGET_MAX: Final[float] = 50.0  # [N]
PULSE_MAX_US: Final[float] = 5000.0  # [µs]
ADC_MIN: Final[int] = -(2**31)
ADC_MAX: Final[int] = 2**31 - 1
RATE_MAX_HZ: Final[float] = 10_000.0
WATCHDOG_MAX_S: Final[float] = 10.0
CAL_A_MAX: Final[float] = 1e12
CAL_N_MAX: Final[float] = 10.0
R_M_MAX: Final[float] = 1e8  # [Ω]
V_SUPPLY_MAX: Final[float] = 30.0  # [V]


def _finite(name: str, x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r} is not a number")
    xf = float(x)
    if not math.isfinite(xf):
        raise ProtocolError(Reject.NOT_FINITE, f"{name}={xf!r}; must be finite")
    return xf


def _in(name: str, x: object, lo: float, hi: float, lo_open: bool = False) -> float:
    xf = _finite(name, x)
    if xf > hi or xf < lo or (lo_open and xf == lo):
        lb = "(" if lo_open else "["
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={xf!r}; allowed {lb}{lo}, {hi}]")
    return xf


def _in32(name: str, x: object, lo: float, hi: float, lo_open: bool = False) -> float:
    """Range check after binary32 rounding (what the receiver will see)."""
    xf = _finite(name, x)
    if abs(xf) > F32_MAX:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={xf!r} does not fit binary32")
    return _in(name, f32(xf), lo, hi, lo_open)


def _int(name: str, x: object, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r} is not an integer")
    if not lo <= x <= hi:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r}; allowed [{lo}, {hi}]")
    return int(x)


_E = TypeVar("_E", bound=IntEnum)


def _enum(name: str, enum: type[_E], x: int) -> _E:
    try:
        return enum(x)
    except (ValueError, TypeError):
        allowed = ", ".join(f"{m.value}={m.name}" for m in enum)
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r}; allowed {allowed}") from None


def _flags(x: object) -> StateFlags:
    known = int(sum(StateFlags))
    if isinstance(x, bool) or not isinstance(x, int) or x < 0 or x & ~known:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"flags={x!r}; allowed bits {known:#x}")
    return StateFlags(x)


def _text(name: str, x: object) -> bytes:
    if not isinstance(x, str):
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r} is not a string")
    raw = x.encode("utf-8", errors="surrogatepass")
    if "\0" in x or len(raw) > NAME_BYTES:
        raise ProtocolError(
            Reject.OUT_OF_RANGE, f"{name}={x!r}; allowed at most {NAME_BYTES} UTF-8 bytes, no NUL"
        )
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r} is not valid UTF-8") from None
    return raw


def _untext(name: str, raw: bytes) -> str:
    body = raw.rstrip(b"\0")
    if b"\0" in body:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={raw!r} has a NUL inside the text")
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={raw!r} is not valid UTF-8") from None


def _zero(name: str, x: int) -> None:
    if x != 0:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{name}={x!r}; reserved, must be 0")


# ----------------------------------------------------------------------------- validation


def _check_finite_all(name_values: Sequence[tuple[str, object]]) -> None:
    # NaN/inf take precedence over range so the reason is the most specific one
    for name, v in name_values:
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(Reject.NOT_FINITE, f"{name}={v!r}; must be finite")


def _validate_command(m: Command) -> tuple:
    _check_finite_all(
        [("t_host", m.t_host), ("alpha", m.alpha), ("beta", m.beta), ("d", m.d),
         ("ttl", m.ttl), ("force_target", m.force_target)]
    )
    return (
        _int("device_id", m.device_id, 0, U16_MAX),
        int(_enum("mode", CommandMode, m.mode)),
        0,
        _int("seq", m.seq, 0, U32_MAX),
        _finite("t_host", m.t_host),
        _in32("alpha", m.alpha, -ANGLE_MAX, ANGLE_MAX),
        _in32("beta", m.beta, -ANGLE_MAX, ANGLE_MAX),
        _in32("d", m.d, 0.0, D_MAX),
        _in32("ttl", m.ttl, 0.0, TTL_MAX, lo_open=True),
        _in32("force_target", m.force_target, 0.0, FORCE_TARGET_MAX),
        _int("epoch", m.epoch, 0, U32_MAX),
    )


def _validate_state(m: State) -> tuple:
    pulses = tuple(m.pulses_us) if isinstance(m.pulses_us, (tuple, list)) else ()
    if len(pulses) != 3:
        raise ProtocolError(Reject.OUT_OF_RANGE, f"pulses_us={m.pulses_us!r}; need 3 values")
    rejected = tuple(m.rejected) if isinstance(m.rejected, (tuple, list)) else ()
    if len(rejected) != N_REJECT:
        raise ProtocolError(
            Reject.OUT_OF_RANGE, f"rejected={m.rejected!r}; need {N_REJECT} counts"
        )
    _check_finite_all(
        [("t_device", m.t_device), ("force", m.force), ("alpha", m.alpha), ("beta", m.beta),
         ("d", m.d), ("force_target", m.force_target), ("force_max", m.force_max)]
        + [(f"pulses_us[{i}]", p) for i, p in enumerate(pulses)]
    )
    return (
        _int("device_id", m.device_id, 0, U16_MAX),
        int(_enum("mode", Mode, m.mode)),
        int(_enum("reason", ModeReason, m.reason)),
        _int("seq", m.seq, 0, U32_MAX),
        _finite("t_device", m.t_device),
        _in32("force", m.force, -FORCE_MAX, FORCE_MAX),
        _int("adc_raw", m.adc_raw, ADC_MIN, ADC_MAX),
        _in32("alpha", m.alpha, -ANGLE_MAX, ANGLE_MAX),
        _in32("beta", m.beta, -ANGLE_MAX, ANGLE_MAX),
        _in32("d", m.d, 0.0, D_MAX),
        *(_in32(f"pulses_us[{i}]", p, 0.0, PULSE_MAX_US) for i, p in enumerate(pulses)),
        int(_flags(m.flags)),
        0,
        *(_int(f"rejected[{Reject(i).name}]", c, 0, U32_MAX) for i, c in enumerate(rejected)),
        _int("watchdog_trips", m.watchdog_trips, 0, U32_MAX),
        _int("overruns", m.overruns, 0, U32_MAX),
        _in32("force_target", m.force_target, 0.0, FORCE_TARGET_MAX),
        _in32("force_max", m.force_max, 0.0, FORCE_TARGET_MAX),
        _int("epoch", m.epoch, 0, U32_MAX),
    )


def _validate_info_request(m: InfoRequest) -> tuple:
    return (_int("device_id", m.device_id, 0, U16_MAX), 0, _int("seq", m.seq, 0, U32_MAX))


def _validate_info(m: Info) -> tuple:
    c, lim = m.calibration, m.limits
    if not isinstance(c, Calibration) or not isinstance(lim, Limits):
        raise ProtocolError(
            Reject.OUT_OF_RANGE, "calibration/limits must be Calibration and Limits instances"
        )
    floats = [("rate_hz", m.rate_hz), ("watchdog_s", m.watchdog_s)]
    floats += [(f"calibration.{k}", getattr(c, k)) for k in c.__dataclass_fields__]
    floats += [(f"limits.{k}", getattr(lim, k)) for k in lim.__dataclass_fields__]
    _check_finite_all(floats)
    fields = (
        _int("device_id", m.device_id, 0, U16_MAX),
        _int("protocol_version", m.protocol_version, 1, 255),
        0,
        _text("name", m.name),
        _text("firmware_version", m.firmware_version),
        _int("geometry_hash", m.geometry_hash, 0, U32_MAX),
        _in32("rate_hz", m.rate_hz, 0.0, RATE_MAX_HZ, lo_open=True),
        _in32("watchdog_s", m.watchdog_s, 0.0, WATCHDOG_MAX_S, lo_open=True),
        _in32("calibration.a", c.a, 0.0, CAL_A_MAX, lo_open=True),
        _in32("calibration.n", c.n, 0.0, CAL_N_MAX, lo_open=True),
        _in32("calibration.break_force", c.break_force, 0.0, FORCE_MAX),
        _in32("calibration.r_m", c.r_m, 0.0, R_M_MAX, lo_open=True),
        _in32("calibration.v_supply", c.v_supply, 0.0, V_SUPPLY_MAX, lo_open=True),
        _in32("limits.tilt_max", lim.tilt_max, 0.0, ANGLE_MAX, lo_open=True),
        _in32("limits.d_max", lim.d_max, 0.0, D_MAX, lo_open=True),
        _in32("limits.force_cap", lim.force_cap, 0.0, FORCE_MAX, lo_open=True),
        _in32("limits.pulse_min_us", lim.pulse_min_us, 0.0, PULSE_MAX_US),
        _in32("limits.pulse_max_us", lim.pulse_max_us, 0.0, PULSE_MAX_US),
        _int("epoch", m.epoch, 0, U32_MAX),
    )
    if f32(lim.pulse_min_us) >= f32(lim.pulse_max_us):
        raise ProtocolError(
            Reject.OUT_OF_RANGE,
            f"limits.pulse_min_us={lim.pulse_min_us!r} must be < pulse_max_us="
            f"{lim.pulse_max_us!r}",
        )
    return fields


_VALIDATORS: dict[type, Callable[[Any], tuple[Any, ...]]] = {
    Command: _validate_command,
    State: _validate_state,
    InfoRequest: _validate_info_request,
    Info: _validate_info,
}


def validate(msg: Message) -> None:
    """Raise :class:`ProtocolError` when ``msg`` is not encodable as the protocol allows."""
    if type(msg) is Command and _command_plainly_valid(msg):  # the host's, every command
        return
    _fields(msg)


def _fields(msg: object) -> tuple:
    fn = _VALIDATORS.get(type(msg))
    if fn is None:
        raise ProtocolError(Reject.BAD_TYPE, f"{type(msg).__name__} is not a protocol message")
    return fn(msg)


# ----------------------------------------------------------------------------- encode


# Header and State layout as one cached Struct ("<" layouts have no padding, so the bytes are
# exactly HEADER.pack(...) + STATE_LAYOUT.pack(...)).
_STATE_WIRE: Final = struct.Struct(HEADER.format + STATE_LAYOUT.format[1:])
_STATE_HEAD: Final = (MAGIC, PROTOCOL_VERSION, int(MsgType.STATE), STATE_LAYOUT.size)
#: every valid value of the flags (known bits only); a set test, no IntFlag arithmetic
_FLAGS_VALID: Final[frozenset[int]] = frozenset(
    v for v in range(int(sum(StateFlags)) + 1) if not v & ~int(sum(StateFlags)))


def _encode_state_fast(m: State) -> bytes | None:
    """The device loop's State, packed in one call when every field is plainly valid.

    Accepts only exact ``int``/``float``/enum types well inside the protocol ranges (the bounds
    are binary32 values, so ``lo <= x <= hi`` implies the same of ``f32(x)``; NaN fails every
    comparison); returns None for anything else, which then takes the full validating path.
    The bytes are identical to that path's (``pack('<f', x) == pack('<f', f32(x))``).
    """
    p, rej = m.pulses_us, m.rejected
    if type(p) is not tuple or len(p) != 3 or type(rej) is not tuple or len(rej) != N_REJECT:
        return None
    p0, p1, p2 = p
    i, f = int, float
    if not (
        type(m.device_id) is i and 0 <= m.device_id <= U16_MAX
        and type(m.seq) is i and 0 <= m.seq <= U32_MAX
        and type(m.adc_raw) is i and ADC_MIN <= m.adc_raw <= ADC_MAX
        and type(m.watchdog_trips) is i and 0 <= m.watchdog_trips <= U32_MAX
        and type(m.overruns) is i and 0 <= m.overruns <= U32_MAX
        and type(m.mode) is Mode and type(m.reason) is ModeReason
        and type(m.flags) is StateFlags and m.flags in _FLAGS_VALID
        and type(m.t_device) is f and -math.inf < m.t_device < math.inf
        and type(m.force) is f and -FORCE_MAX <= m.force <= FORCE_MAX
        and type(m.alpha) is f and -ANGLE_MAX <= m.alpha <= ANGLE_MAX
        and type(m.beta) is f and -ANGLE_MAX <= m.beta <= ANGLE_MAX
        and type(m.d) is f and 0.0 <= m.d <= D_MAX
        and type(p0) is f and 0.0 <= p0 <= PULSE_MAX_US
        and type(p1) is f and 0.0 <= p1 <= PULSE_MAX_US
        and type(p2) is f and 0.0 <= p2 <= PULSE_MAX_US
        and type(m.force_target) is f and 0.0 <= m.force_target <= FORCE_TARGET_MAX
        and type(m.force_max) is f and 0.0 <= m.force_max <= FORCE_TARGET_MAX
        and type(m.epoch) is i and 0 <= m.epoch <= U32_MAX
    ):
        return None
    for c in rej:
        if type(c) is not i or not 0 <= c <= U32_MAX:
            return None
    return _STATE_WIRE.pack(
        *_STATE_HEAD, m.device_id, int(m.mode), int(m.reason), m.seq, m.t_device, m.force,
        m.adc_raw, m.alpha, m.beta, m.d, p0, p1, p2, int(m.flags), 0, *rej, m.watchdog_trips,
        m.overruns, m.force_target, m.force_max, m.epoch)


_COMMAND_WIRE: Final = struct.Struct(HEADER.format + COMMAND_LAYOUT.format[1:])
_COMMAND_HEAD: Final = (MAGIC, PROTOCOL_VERSION, int(MsgType.COMMAND), COMMAND_LAYOUT.size)
#: the smallest ttl the fast path takes [s]: anything above rounds to a non-zero binary32, so
#: ``0 < ttl`` then holds after the rounding too (smaller ones take the full path)
_TTL_FAST_MIN: Final[float] = 1e-30


def _encode_command_fast(m: Command) -> bytes | None:
    """The host's Command, packed in one call when every field is plainly valid.

    Same rule as :func:`_encode_state_fast`: exact types, values inside the binary32 bounds
    (NaN fails every comparison); anything else returns None and takes the validating path.
    """
    if not _command_plainly_valid(m):
        return None
    return _COMMAND_WIRE.pack(
        *_COMMAND_HEAD, m.device_id, int(m.mode), 0, m.seq, m.t_host, m.alpha, m.beta, m.d,
        m.ttl, m.force_target, m.epoch)


def _command_plainly_valid(m: Command) -> bool:
    """Exact types and every value inside its binary32 bound (so valid for the full path)."""
    f = float
    return bool(
        type(m.device_id) is int and 0 <= m.device_id <= U16_MAX
        and type(m.seq) is int and 0 <= m.seq <= U32_MAX
        and type(m.mode) is CommandMode
        and type(m.t_host) is f and -math.inf < m.t_host < math.inf
        and type(m.alpha) is f and -ANGLE_MAX <= m.alpha <= ANGLE_MAX
        and type(m.beta) is f and -ANGLE_MAX <= m.beta <= ANGLE_MAX
        and type(m.d) is f and 0.0 <= m.d <= D_MAX
        and type(m.ttl) is f and _TTL_FAST_MIN < m.ttl <= TTL_MAX
        and type(m.force_target) is f and 0.0 <= m.force_target <= FORCE_TARGET_MAX
        and type(m.epoch) is int and 0 <= m.epoch <= U32_MAX
    )


def encode(msg: Message) -> bytes:
    """Encode one message to its fixed little-endian layout (header included).

    Raises :class:`ProtocolError` (BAD_TYPE, NOT_FINITE, OUT_OF_RANGE) for a message the
    protocol does not allow, so nothing undecodable is ever sent. A Command or State that is
    plainly valid (the host's, the device loop's) is packed by one cached Struct.
    """
    t = type(msg)
    if t is State:
        raw = _encode_state_fast(msg)  # type: ignore[arg-type]
        if raw is not None:
            return raw
    elif t is Command:
        raw = _encode_command_fast(msg)  # type: ignore[arg-type]
        if raw is not None:
            return raw
    mtype = TYPE_OF.get(type(msg))
    if mtype is None:
        raise ProtocolError(Reject.BAD_TYPE, f"{type(msg).__name__} is not a protocol message")
    values = _fields(msg)
    layout = LAYOUTS[mtype]
    try:
        payload = layout.pack(*values)
    except (struct.error, OverflowError) as e:  # defensive: ranges are checked above
        raise ProtocolError(Reject.OUT_OF_RANGE, f"{mtype.name}: {e}") from None
    return HEADER.pack(MAGIC, PROTOCOL_VERSION, int(mtype), layout.size) + payload


# ----------------------------------------------------------------------------- decode


def peek_type(buf: bytes) -> MsgType:
    """Check the header of ``buf`` and return its message type (ProtocolError otherwise)."""
    if len(buf) < HEADER.size:
        raise ProtocolError(
            Reject.BAD_LENGTH, f"{len(buf)} bytes; a header needs {HEADER.size}"
        )
    magic, version, mtype, length = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ProtocolError(Reject.BAD_MAGIC, f"magic={magic.hex()}; expected {MAGIC.hex()}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            Reject.BAD_VERSION, f"version={version}; this side speaks {PROTOCOL_VERSION}"
        )
    try:
        t = MsgType(mtype)
    except ValueError:
        raise ProtocolError(
            Reject.BAD_TYPE, f"type={mtype}; known {[int(m) for m in MsgType]}"
        ) from None
    size = LAYOUTS[t].size
    if length != size:
        raise ProtocolError(Reject.BAD_LENGTH, f"{t.name} length field={length}; fixed {size}")
    if len(buf) != HEADER.size + size:
        raise ProtocolError(
            Reject.BAD_LENGTH, f"{t.name} buffer of {len(buf)} bytes; fixed {HEADER.size + size}"
        )
    return t


# Decoding fast paths: the exact header of a Command or State (magic, version, type and
# length in one comparison) and the buffer's exact size, then the same checks as the full path
# written out inline. Anything that fails them is decoded again by the full path, which names
# the reason (so the outcome, message or ProtocolError, is always the full path's).
_COMMAND_HEADER_BYTES: Final[bytes] = HEADER.pack(*_COMMAND_HEAD)
_STATE_HEADER_BYTES: Final[bytes] = HEADER.pack(*_STATE_HEAD)
_COMMAND_SIZE: Final[int] = HEADER.size + COMMAND_LAYOUT.size
_STATE_SIZE: Final[int] = HEADER.size + STATE_LAYOUT.size
_COMMAND_MODES: Final[dict[int, CommandMode]] = {int(m): m for m in CommandMode}
_MODES: Final[dict[int, Mode]] = {int(m): m for m in Mode}
_REASONS: Final[dict[int, ModeReason]] = {int(m): m for m in ModeReason}
_STATE_FLAGS: Final[dict[int, StateFlags]] = {v: StateFlags(v) for v in _FLAGS_VALID}
_new = object.__new__


def _decode_command_fast(b: bytes) -> Command | None:
    """A Command whose header and size are exact; None if any check fails."""
    dev, mode, res, seq, t_host, alpha, beta, d, ttl, ft, ep = COMMAND_LAYOUT.unpack_from(b, 6)
    cmode = _COMMAND_MODES.get(mode)
    if not (
        res == 0 and cmode is not None and -math.inf < t_host < math.inf
        and -ANGLE_MAX <= alpha <= ANGLE_MAX and -ANGLE_MAX <= beta <= ANGLE_MAX
        and 0.0 <= d <= D_MAX and 0.0 < ttl <= TTL_MAX and 0.0 <= ft <= FORCE_TARGET_MAX
    ):
        return None
    # A frozen dataclass's __init__ sets each field through object.__setattr__; filling the
    # instance dict at once gives the same object (fields, eq, hash, repr, pickle) for less.
    msg = _new(Command)
    msg.__dict__.update(device_id=dev, seq=seq, t_host=t_host, alpha=alpha, beta=beta, d=d,
                        ttl=ttl, mode=cmode, force_target=ft, epoch=ep)
    return msg


def _decode_state_fast(b: bytes) -> State | None:
    """A State whose header and size are exact; None if any check fails."""
    v = STATE_LAYOUT.unpack_from(b, 6)
    dev, mode, reason, seq, t_dev, force, adc, alpha, beta, d, p0, p1, p2, flags, res = v[:15]
    smode, sreason, sflags = _MODES.get(mode), _REASONS.get(reason), _STATE_FLAGS.get(flags)
    ft, fmax = v[17 + N_REJECT], v[18 + N_REJECT]
    if not (
        res == 0 and smode is not None and sreason is not None and sflags is not None
        and -math.inf < t_dev < math.inf and -FORCE_MAX <= force <= FORCE_MAX
        and -ANGLE_MAX <= alpha <= ANGLE_MAX and -ANGLE_MAX <= beta <= ANGLE_MAX
        and 0.0 <= d <= D_MAX and 0.0 <= p0 <= PULSE_MAX_US and 0.0 <= p1 <= PULSE_MAX_US
        and 0.0 <= p2 <= PULSE_MAX_US
        and 0.0 <= ft <= FORCE_TARGET_MAX and 0.0 <= fmax <= FORCE_TARGET_MAX
    ):
        return None
    msg = _new(State)
    msg.__dict__.update(
        device_id=dev, seq=seq, t_device=t_dev, force=force, adc_raw=adc, alpha=alpha,
        beta=beta, d=d, pulses_us=(p0, p1, p2), mode=smode, reason=sreason,
        rejected=v[15 : 15 + N_REJECT], watchdog_trips=v[15 + N_REJECT],
        overruns=v[16 + N_REJECT], flags=sflags, force_target=ft, force_max=fmax,
        epoch=v[19 + N_REJECT])
    return msg


def decode(buf: bytes | bytearray | memoryview) -> Message:
    """Decode one message; raises :class:`ProtocolError` (and nothing else) when invalid."""
    if type(buf) is bytes:  # the links' common case: one Command or State
        n = len(buf)
        if n == _COMMAND_SIZE and buf.startswith(_COMMAND_HEADER_BYTES):
            cmd = _decode_command_fast(buf)
            if cmd is not None:
                return cmd
        elif n == _STATE_SIZE and buf.startswith(_STATE_HEADER_BYTES):
            st = _decode_state_fast(buf)
            if st is not None:
                return st
    try:
        b = bytes(buf)
    except (TypeError, ValueError):
        raise ProtocolError(Reject.BAD_LENGTH, f"{type(buf).__name__} is not a buffer") from None
    t = peek_type(b)
    v = LAYOUTS[t].unpack_from(b, HEADER.size)
    if t is MsgType.COMMAND:
        dev, mode, res, seq, t_host, alpha, beta, d, ttl, force_target, epoch = v
        _zero("reserved", res)
        msg: Message = Command(
            device_id=dev, seq=seq, t_host=t_host, alpha=alpha, beta=beta, d=d, ttl=ttl,
            mode=_enum("mode", CommandMode, mode), force_target=force_target, epoch=epoch,
        )
    elif t is MsgType.STATE:
        dev, mode, reason, seq, t_dev, force, adc, alpha, beta, d, p0, p1, p2, flags, res = v[:15]
        _zero("reserved", res)
        msg = State(
            device_id=dev, seq=seq, t_device=t_dev, force=force, adc_raw=adc, alpha=alpha,
            beta=beta, d=d, pulses_us=(p0, p1, p2), mode=_enum("mode", Mode, mode),
            reason=_enum("reason", ModeReason, reason), rejected=tuple(v[15 : 15 + N_REJECT]),
            watchdog_trips=v[15 + N_REJECT], overruns=v[16 + N_REJECT], flags=_flags(flags),
            force_target=v[17 + N_REJECT], force_max=v[18 + N_REJECT],
            epoch=v[19 + N_REJECT],
        )
    elif t is MsgType.INFO_REQUEST:
        dev, res, seq = v
        _zero("reserved", res)
        msg = InfoRequest(device_id=dev, seq=seq)
    else:
        dev, pver, res, name, fw, ghash, rate, wd = v[:8]
        _zero("reserved", res)
        msg = Info(
            device_id=dev, name=_untext("name", name), firmware_version=_untext(
                "firmware_version", fw), protocol_version=pver,
            calibration=Calibration(*v[8:13]), limits=Limits(*v[13:18]),
            geometry_hash=ghash, rate_hz=rate, watchdog_s=wd, epoch=v[18],
        )
    _fields(msg)  # finiteness and ranges, same rules as encode
    return msg


def frame_version(buf: bytes | bytearray | memoryview) -> int | None:
    """The protocol version a frame says it speaks (its header's byte 2), when its magic is
    this protocol's and that version is not this side's; None otherwise. The header keeps its
    place in every version, so a receiver can name a peer of another version
    (``BAD_VERSION``) without knowing its layouts."""
    try:
        b = bytes(buf[:3])
    except (TypeError, ValueError):
        return None
    if len(b) < 3 or b[:2] != MAGIC or b[2] == PROTOCOL_VERSION:
        return None
    return b[2]


def version_mismatch_text(what: str, theirs: int) -> str:
    """One line naming both versions and the fix: ``what`` speaks ``theirs``, this side
    :data:`PROTOCOL_VERSION`."""
    if theirs < PROTOCOL_VERSION:
        fix = ("update the thimble: thimble-host deploy <user>@<pi> --config <its config> "
               "(installs this checkout's pi-thimble)")
    else:
        fix = "update this host (git pull, make env) to a release that speaks it"
    return (f"{what} speaks protocol version {theirs}, this host speaks {PROTOCOL_VERSION}: "
            f"{fix}")


def message_seq(msg: Message) -> int | None:
    """The sender's sequence number of ``msg`` (Info carries none)."""
    return getattr(msg, "seq", None)


__all__ = [
    "ADC_MAX", "ADC_MIN", "ANGLE_MAX", "Calibration", "Command", "CommandMode", "D_MAX",
    "FORCE_MAX", "FORCE_TARGET_MAX", "HEADER", "Info", "InfoRequest", "LAYOUTS", "Limits",
    "MAGIC", "MAX_SIZE", "Message", "Mode", "ModeReason", "MsgType", "N_REJECT",
    "PROTOCOL_VERSION", "PULSE_MAX_US", "ProtocolError", "Reject", "SIZE", "State",
    "StateFlags", "TTL_MAX", "TYPE_OF", "decode", "encode", "f32", "frame_version",
    "message_seq", "peek_type", "validate", "version_mismatch_text",
]
