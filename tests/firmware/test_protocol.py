"""pi_thimble.protocol: golden vectors (from docs/protocol.md), round trips, every rejection.

Run ``python tests/firmware/test_protocol.py`` to print the golden block for the doc.
"""

from __future__ import annotations

import importlib.util
import math
import re
import struct
import sys
from dataclasses import fields, replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pi_thimble import canmap, framing
from pi_thimble.errors import ThimbleError
from pi_thimble.protocol import (
    COMMAND_LAYOUT,
    HEADER,
    INFO_LAYOUT,
    MAGIC,
    N_REJECT,
    PROTOCOL_VERSION,
    SIZE,
    STATE_LAYOUT,
    Calibration,
    Command,
    CommandMode,
    Info,
    InfoRequest,
    Limits,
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

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "protocol.md"

# ------------------------------------------------------------------ golden messages

GOLDEN_MESSAGES: dict[str, object] = {
    "command-pose": Command(
        device_id=1, seq=42, t_host=1234.5, alpha=0.25, beta=-0.125, d=0.002, ttl=0.1,
        epoch=0x5EED1234,
    ),
    "command-force": Command(
        device_id=2, seq=0xDEADBEEF, t_host=0.0, alpha=0.0, beta=0.1, d=0.0, ttl=0.05,
        mode=CommandMode.FORCE, force_target=1.5, epoch=0xCAFEF00D,
    ),
    "state-active": State(
        device_id=1, seq=1000, t_device=567.25, force=1.25, adc_raw=312, alpha=0.25,
        beta=-0.125, d=0.002, pulses_us=(1500.0, 1437.5, 1562.5), mode=Mode.ACTIVE,
        reason=ModeReason.NONE, rejected=(0, 0, 0, 0, 0, 2, 1, 0, 3, 0, 0, 5),
        watchdog_trips=1, overruns=4, flags=StateFlags.CALIBRATED | StateFlags.SATURATED,
        force_target=1.5, force_max=2.25, epoch=0x5EED1234,
    ),
    "state-safe-watchdog": State(
        device_id=1, seq=1001, t_device=567.3, force=0.0, adc_raw=0, alpha=0.0, beta=0.0,
        # the safe pose's pulses with the default geometry (1366.67 µs, as binary32)
        d=0.0, pulses_us=(1366.6666259765625,) * 3, mode=Mode.SAFE, reason=ModeReason.WATCHDOG,
        rejected=(0,) * N_REJECT, watchdog_trips=2, overruns=0,
        flags=StateFlags.FEEDBACK_STALE | StateFlags.CALIBRATED, epoch=0x5EED1234,
    ),
    "info-request": InfoRequest(device_id=1, seq=7),
    "info": Info(
        device_id=1, name="index", firmware_version="0.1.0", protocol_version=2,
        calibration=Calibration(a=2.5, n=1.0, break_force=0.2, r_m=10000.0, v_supply=3.3),
        limits=Limits(
            tilt_max=0.5236, d_max=0.004, force_cap=8.0, pulse_min_us=1000.0,
            pulse_max_us=2000.0,
        ),
        geometry_hash=0x1234ABCD, rate_hz=100.0, watchdog_s=0.05, epoch=0x5EED1234,
    ),
}
SERIAL_GOLDEN = ("command-pose", "state-active")
CAN_GOLDEN = ("command-pose", "info-request", "state-active")


def golden_lines() -> list[str]:
    """The golden block of docs/protocol.md, as this code produces it."""
    out = []
    for name, msg in GOLDEN_MESSAGES.items():
        out.append(f"{name} {encode(msg).hex()}")
    for name in SERIAL_GOLDEN:
        out.append(f"serial-{name} {framing.frame(encode(GOLDEN_MESSAGES[name])).hex()}")
    for name in CAN_GOLDEN:
        frames = canmap.to_frames(GOLDEN_MESSAGES[name])
        out.append(f"can-{name} " + " ".join(f"{f.arbitration_id:08x}#{f.data.hex()}"
                                             for f in frames))
    return out


def doc_vectors() -> dict[str, str]:
    """name → vector text, parsed from the golden block of docs/protocol.md."""
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"<!-- golden:begin -->\s*```text\n(.*?)```\s*<!-- golden:end -->", text, re.S)
    assert m, "docs/protocol.md has no golden block"
    out = {}
    for line in m.group(1).splitlines():
        if line.strip():
            name, _, vec = line.strip().partition(" ")
            out[name] = vec.strip()
    return out


def same(a: object, b: object) -> bool:
    """Field-wise equality with binary32 tolerance for floats (and recursion)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__"):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    return a == b


# ------------------------------------------------------------------ golden vectors


def test_doc_golden_block_is_current():
    """The doc's vectors are exactly what the code produces (regenerate by running this file)."""
    want = dict(line.split(" ", 1) for line in golden_lines())
    assert doc_vectors() == want


@pytest.mark.parametrize("name", list(GOLDEN_MESSAGES))
def test_golden_vector_byte_for_byte(name):
    vec = bytes.fromhex(doc_vectors()[name])
    msg = GOLDEN_MESSAGES[name]
    assert encode(msg) == vec
    got = decode(vec)
    assert same(got, msg)
    assert encode(got) == vec
    assert len(vec) == SIZE[type(msg)]


@pytest.mark.parametrize("name", SERIAL_GOLDEN)
def test_golden_serial_frames(name):
    vec = bytes.fromhex(doc_vectors()[f"serial-{name}"])
    assert framing.frame(encode(GOLDEN_MESSAGES[name])) == vec
    out = framing.Deframer().feed(vec)
    assert out == [encode(GOLDEN_MESSAGES[name])]


@pytest.mark.parametrize("name", CAN_GOLDEN)
def test_golden_can_frames(name):
    frames = []
    for item in doc_vectors()[f"can-{name}"].split():
        arb, _, data = item.partition("#")
        frames.append(canmap.CanFrame(int(arb, 16), bytes.fromhex(data)))
    assert canmap.to_frames(GOLDEN_MESSAGES[name]) == frames
    r = canmap.CanReassembler()
    out = [r.feed(f.arbitration_id, f.data) for f in frames]
    assert out[:-1] == [None] * (len(frames) - 1)
    got = out[-1]
    msg = GOLDEN_MESSAGES[name]
    if isinstance(msg, State):  # one counter per group on CAN: slot seq % 14
        k = msg.seq % canmap.N_COUNTERS
        counters = [0] * canmap.N_COUNTERS
        counters[k] = (*msg.rejected, msg.watchdog_trips, msg.overruns)[k]
        msg = replace(msg, rejected=tuple(counters[:N_REJECT]),
                      watchdog_trips=counters[N_REJECT], overruns=counters[N_REJECT + 1])
    assert same(got, msg)


def test_header_and_sizes():
    assert MAGIC == b"PT" and PROTOCOL_VERSION == 2 and HEADER.size == 6
    assert SIZE == {Command: 46, State: 126, InfoRequest: 14, Info: 98}
    assert N_REJECT == 12 and [r.value for r in Reject] == list(range(12))
    assert Reject.WRONG_EPOCH == 11


def test_protocol_error_is_a_thimble_error():
    with pytest.raises(ThimbleError) as ei:
        decode(b"")
    assert isinstance(ei.value, ProtocolError) and ei.value.reason is Reject.BAD_LENGTH
    assert "BAD_LENGTH" in str(ei.value) and ei.value.detail


# ------------------------------------------------------------------ round trips (hypothesis)

f32s = st.floats(width=32, allow_nan=False, allow_infinity=False)


def f32_in(lo: float, hi: float):
    return st.floats(min_value=f32(lo), max_value=f32(hi), width=32, allow_nan=False)


times = st.floats(allow_nan=False, allow_infinity=False)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
angles = f32_in(-f32(math.pi), f32(math.pi))
texts = st.text(max_size=16).filter(lambda s: "\0" not in s and len(s.encode()) <= 16)

commands = st.builds(
    Command, device_id=u16, seq=u32, t_host=times, alpha=angles, beta=angles,
    d=f32_in(0.0, f32(0.05)), ttl=f32_in(1e-6, 10.0), mode=st.sampled_from(CommandMode),
    force_target=f32_in(0.0, 50.0), epoch=u32,
)
states = st.builds(
    State, device_id=u16, seq=u32, t_device=times, force=f32_in(-100.0, 100.0),
    adc_raw=st.integers(-(2**31), 2**31 - 1), alpha=angles, beta=angles,
    d=f32_in(0.0, f32(0.05)), pulses_us=st.tuples(*[f32_in(0.0, 5000.0)] * 3),
    mode=st.sampled_from(Mode), reason=st.sampled_from(ModeReason),
    rejected=st.tuples(*[u32] * N_REJECT), watchdog_trips=u32, overruns=u32,
    flags=st.integers(0, 15).map(StateFlags), epoch=u32,
)
requests = st.builds(InfoRequest, device_id=u16, seq=u32)
pulse_pairs = st.tuples(f32_in(0.0, 5000.0), f32_in(0.0, 5000.0)).filter(lambda p: p[0] < p[1])
infos = st.builds(
    lambda dev, name, fw, pv, cal, lim, pp, gh, rate, wd, ep: Info(
        dev, name, fw, pv, cal, Limits(*lim, *pp), gh, rate, wd, ep),
    u16, texts, texts, st.integers(1, 255),
    st.builds(Calibration, f32_in(1e-6, 1e12), f32_in(1e-3, 10.0), f32_in(0.0, 100.0),
              f32_in(1.0, 1e8), f32_in(0.1, 30.0)),
    st.tuples(f32_in(1e-3, f32(math.pi)), f32_in(1e-6, f32(0.05)), f32_in(1e-3, 100.0)),
    pulse_pairs, u32, f32_in(1e-3, 10000.0), f32_in(1e-3, 10.0), u32,
)
messages = st.one_of(commands, states, requests, infos)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_round_trip_exact(msg):
    buf = encode(msg)
    assert len(buf) == SIZE[type(msg)]
    got = decode(buf)
    assert got == msg
    assert encode(got) == buf


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.0, 0.05), st.floats(1e-3, 10.0))
def test_round_trip_any_double_is_binary32_rounded(alpha, beta, d, ttl):
    msg = Command(device_id=5, seq=1, t_host=1.0, alpha=alpha, beta=beta, d=d, ttl=ttl)
    got = decode(encode(msg))
    assert got.alpha == f32(alpha) and got.beta == f32(beta) and got.d == f32(d)
    assert got.ttl == f32(ttl)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=160))
def test_any_bytes_decode_or_reject(buf):
    try:
        msg = decode(buf)
    except ProtocolError as e:
        assert isinstance(e.reason, Reject)
    else:
        assert encode(msg) == buf  # a buffer that decodes is canonical


@settings(max_examples=300, deadline=None)
@given(messages, st.data())
def test_mutated_frames_decode_or_reject(msg, data):
    buf = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    try:
        got = decode(bytes(buf))
    except ProtocolError:
        return
    assert encode(got) == bytes(buf)


def _outcome(buf: bytes | bytearray):
    try:
        return ("ok", decode(buf))
    except ProtocolError as e:
        return ("rejected", e.reason)


@settings(max_examples=500, deadline=None)
@given(st.one_of(commands, states), st.data())
def test_fast_decode_paths_agree_with_the_full_decoder(msg, data):
    """decode(bytes) takes the one-Struct fast path for Command/State; a bytearray always takes
    the full path. Both must give the same message or the same rejection reason, for the
    exact frames and for frames with bytes mutated (header, reserved bytes, values)."""
    buf = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(0, 3))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    assert _outcome(bytes(buf)) == _outcome(bytearray(buf))


def test_pytest_fuzz_small():
    """The long fuzz script's own loops, run briefly (scripts/fuzz_protocol.py runs ≥100k)."""
    path = ROOT / "scripts" / "fuzz_protocol.py"
    spec = importlib.util.spec_from_file_location("fuzz_protocol", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_protocol", mod)  # dataclasses look their module up
    spec.loader.exec_module(mod)
    results = mod.run(cases=1500, seed=1234)
    assert [r.name for r in results][3:] == ["zenoh info queries", "acceptance (2 senders)"]
    for r in results:
        assert r.cases >= {"zenoh info queries": 30, "acceptance (2 senders)": 100}.get(
            r.name, 1500)
        assert r.escapes == [], f"{r.name}: {r.escapes[:3]}"
        assert r.accepted > 0 and r.rejected > 0  # both paths exercised


# ------------------------------------------------------------------ every rejection reason

CMD = GOLDEN_MESSAGES["command-pose"]
STATE = GOLDEN_MESSAGES["state-active"]
INFO = GOLDEN_MESSAGES["info"]


def offset(layout: struct.Struct, index: int) -> int:
    """Byte offset (whole message) of field ``index`` of ``layout``."""
    fmt = layout.format
    parts = re.findall(r"(\d*)([a-zA-Z])", fmt[1:])
    pos, k = 0, 0
    for count, code in parts:
        n = int(count) if count else 1
        if code == "s":
            if k == index:
                return HEADER.size + pos
            pos += n
            k += 1
            continue
        for _ in range(n):
            if k == index:
                return HEADER.size + pos
            pos += struct.calcsize("<" + code)
            k += 1
    raise IndexError(index)


def patched(msg, layout, index: int, fmt: str, value) -> bytes:
    buf = bytearray(encode(msg))
    struct.pack_into("<" + fmt, buf, offset(layout, index), value)
    return bytes(buf)


def reason_of(buf: bytes) -> Reject:
    with pytest.raises(ProtocolError) as ei:
        decode(buf)
    return ei.value.reason


def test_reject_bad_magic():
    buf = bytearray(encode(CMD))
    buf[0:2] = b"XX"
    assert reason_of(bytes(buf)) is Reject.BAD_MAGIC


def test_reject_bad_version():
    buf = bytearray(encode(CMD))
    for v in (1, 3, 0, 255):
        buf[2] = v
        assert reason_of(bytes(buf)) is Reject.BAD_VERSION


V1_HDR = struct.Struct("<2sBBH")


def _v1(mtype: int, body: bytes) -> bytes:
    """A version-1 frame (the layouts of the previous release, packed by hand)."""
    return V1_HDR.pack(b"PT", 1, mtype, len(body)) + body


V1_FRAMES = {  # version 1: Command 42 bytes, State 118, InfoRequest 14, Info 94
    "command": _v1(1, struct.pack("<HBBIdfffff", 1, 0, 0, 42, 1234.5, 0.25, -0.125, 0.002,
                                  0.1, 0.0)),
    "state": _v1(2, bytes(112)),
    "info_request": _v1(3, struct.pack("<HHI", 1, 0, 7)),
    "info": _v1(4, struct.pack("<HBB", 1, 1, 0) + bytes(84)),
}


@pytest.mark.parametrize("kind", list(V1_FRAMES))
def test_a_version_1_frame_is_bad_version_never_bad_length(kind):
    """Every layout changed size in version 2: the version byte is checked before the
    length, so an old peer's frame is named by its version, and frame_version reads it."""
    from pi_thimble.protocol import frame_version

    buf = V1_FRAMES[kind]
    with pytest.raises(ProtocolError) as ei:
        decode(buf)
    assert ei.value.reason is Reject.BAD_VERSION
    assert "version=1" in ei.value.detail and "speaks 2" in ei.value.detail
    assert frame_version(buf) == 1
    assert frame_version(encode(CMD)) is None and frame_version(b"XX\x01") is None


def test_version_mismatch_text_names_both_versions_and_the_fix():
    from pi_thimble.protocol import version_mismatch_text

    old = version_mismatch_text("thimble 3", 1)
    assert "version 1" in old and "speaks 2" in old and "thimble-host deploy" in old
    assert "\n" not in old
    assert "update this host" in version_mismatch_text("thimble 3", 3)


def test_reject_bad_type():
    buf = bytearray(encode(CMD))
    for t in (0, 5, 255):
        buf[3] = t
        assert reason_of(bytes(buf)) is Reject.BAD_TYPE
    with pytest.raises(ProtocolError) as ei:
        encode("not a message")  # type: ignore[arg-type]
    assert ei.value.reason is Reject.BAD_TYPE


@pytest.mark.parametrize("case", ["empty", "short-header", "truncated", "extra", "length-field",
                                  "type-swap"])
def test_reject_bad_length(case):
    buf = encode(CMD)
    if case == "empty":
        bad = b""
    elif case == "short-header":
        bad = buf[:5]
    elif case == "truncated":
        bad = buf[:-1]
    elif case == "extra":
        bad = buf + b"\0"
    elif case == "length-field":
        bad = buf[:4] + struct.pack("<H", 35) + buf[6:]
    else:  # a Command body under a State header
        bad = buf[:3] + bytes([2]) + buf[4:]
    assert reason_of(bad) is Reject.BAD_LENGTH


def test_reject_bad_crc_in_framing():
    fr = bytearray(framing.frame(encode(CMD)))
    fr[10] ^= 0x40
    (err,) = framing.Deframer().feed(bytes(fr))
    assert isinstance(err, ProtocolError) and err.reason is Reject.BAD_CRC


@pytest.mark.parametrize("index,fmt", [(4, "d"), (5, "f"), (6, "f"), (7, "f"), (8, "f"), (9, "f")])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_reject_not_finite_command(index, fmt, value):
    assert reason_of(patched(CMD, COMMAND_LAYOUT, index, fmt, value)) is Reject.NOT_FINITE


@pytest.mark.parametrize("index", [4, 5, 7, 8, 9, 10, 11, 12])
def test_reject_not_finite_state(index):
    fmt = "d" if index == 4 else "f"
    assert reason_of(patched(STATE, STATE_LAYOUT, index, fmt, math.nan)) is Reject.NOT_FINITE


@pytest.mark.parametrize("index", range(6, 18))  # the floats (18: the epoch, a u32)
def test_reject_not_finite_info(index):
    assert reason_of(patched(INFO, INFO_LAYOUT, index, "f", math.inf)) is Reject.NOT_FINITE


def test_encode_refuses_not_finite():
    for f in ("t_host", "alpha", "beta", "d", "ttl", "force_target"):
        with pytest.raises(ProtocolError) as ei:
            encode(replace(CMD, **{f: math.nan}))
        assert ei.value.reason is Reject.NOT_FINITE, f


COMMAND_OUT_OF_RANGE = [
    (1, "B", 2, "mode"), (2, "B", 1, "reserved"), (5, "f", 3.2, "alpha"), (5, "f", -3.2, "alpha"),
    (6, "f", 4.0, "beta"), (7, "f", -1e-6, "d"), (7, "f", 0.0501, "d"), (8, "f", 0.0, "ttl"),
    (8, "f", -1.0, "ttl"), (8, "f", 10.5, "ttl"), (9, "f", -0.1, "force_target"),
    (9, "f", 50.5, "force_target"),
]


@pytest.mark.parametrize("index,fmt,value,name", COMMAND_OUT_OF_RANGE)
def test_reject_out_of_range_command(index, fmt, value, name):
    with pytest.raises(ProtocolError) as ei:
        decode(patched(CMD, COMMAND_LAYOUT, index, fmt, value))
    assert ei.value.reason is Reject.OUT_OF_RANGE
    assert name in ei.value.detail  # the message names the field


STATE_OUT_OF_RANGE = [
    (1, "B", 4, "mode"), (2, "B", 10, "reason"), (5, "f", 100.5, "force"),
    (7, "f", 3.5, "alpha"), (9, "f", 0.06, "d"), (10, "f", -1.0, "pulses_us[0]"),
    (12, "f", 5001.0, "pulses_us[2]"), (13, "H", 16, "flags"), (14, "H", 1, "reserved"),
]


@pytest.mark.parametrize("index,fmt,value,name", STATE_OUT_OF_RANGE)
def test_reject_out_of_range_state(index, fmt, value, name):
    with pytest.raises(ProtocolError) as ei:
        decode(patched(STATE, STATE_LAYOUT, index, fmt, value))
    assert ei.value.reason is Reject.OUT_OF_RANGE
    assert name in ei.value.detail


INFO_OUT_OF_RANGE = [
    (1, "B", 0, "protocol_version"), (2, "B", 3, "reserved"), (3, "16s", b"ab\0cd", "name"),
    (3, "16s", b"\xff\xfe", "name"), (4, "16s", b"\xc3", "firmware_version"),
    (6, "f", 0.0, "rate_hz"), (7, "f", 11.0, "watchdog_s"), (8, "f", -1.0, "calibration.a"),
    (9, "f", 0.0, "calibration.n"), (11, "f", 0.0, "calibration.r_m"),
    (13, "f", 3.5, "limits.tilt_max"), (14, "f", 0.0, "limits.d_max"),
    (16, "f", 2500.0, "pulse_min_us"), (17, "f", 6000.0, "limits.pulse_max_us"),
]


@pytest.mark.parametrize("index,fmt,value,name", INFO_OUT_OF_RANGE)
def test_reject_out_of_range_info(index, fmt, value, name):
    with pytest.raises(ProtocolError) as ei:
        decode(patched(INFO, INFO_LAYOUT, index, fmt, value))
    assert ei.value.reason is Reject.OUT_OF_RANGE
    assert name in ei.value.detail


@pytest.mark.parametrize("change", [
    {"device_id": -1}, {"device_id": 65536}, {"seq": 2**32}, {"seq": -1}, {"alpha": 1e39},
    {"mode": 7}, {"seq": 1.5}, {"alpha": "0.1"},
])
def test_encode_refuses_out_of_range(change):
    with pytest.raises(ProtocolError) as ei:
        encode(replace(CMD, **change))
    assert ei.value.reason is Reject.OUT_OF_RANGE


def test_encode_refuses_bad_state_and_info():
    for bad in (replace(STATE, rejected=(0,) * 10), replace(STATE, pulses_us=(1.0, 2.0)),
                replace(STATE, flags=64), replace(STATE, adc_raw=2**31),
                replace(INFO, name="x" * 17), replace(INFO, name="a\0b"),
                replace(INFO, name="ééééééééé"), replace(INFO, calibration=(1, 2, 3, 4, 5))):
        with pytest.raises(ProtocolError) as ei:
            validate(bad)
        assert ei.value.reason is Reject.OUT_OF_RANGE, bad


def test_bounds_are_accepted_after_binary32_rounding():
    edge = replace(CMD, alpha=math.pi, beta=-math.pi, d=0.05, ttl=10.0, force_target=50.0)
    got = decode(encode(edge))
    assert got.alpha == f32(math.pi) and got.d == f32(0.05)


if __name__ == "__main__":
    print("<!-- golden:begin -->\n```text")
    print("\n".join(golden_lines()))
    print("```\n<!-- golden:end -->")
