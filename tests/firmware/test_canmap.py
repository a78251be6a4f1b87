"""pi_thimble.canmap: group layouts, quantised round trips, a reassembler that checks sequence."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pi_thimble import canmap
from pi_thimble.canmap import CanKind, CanReassembler, make_id, parse_id, to_frames
from pi_thimble.protocol import (
    ANGLE_MAX,
    N_REJECT,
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
)

CMD = Command(device_id=9, seq=100, t_host=12.25, alpha=0.3, beta=-0.2, d=0.003, ttl=0.1,
              mode=CommandMode.FORCE, force_target=2.5, epoch=0xA5A5F00D)
ST = State(device_id=9, seq=26, t_device=3.5, force=1.75, adc_raw=-1234, alpha=0.1, beta=0.2,
           d=0.002, pulses_us=(1500.0, 1400.5, 1600.25), mode=Mode.ACTIVE,
           reason=ModeReason.NONE, rejected=tuple(range(10, 10 + N_REJECT)),
           watchdog_trips=77, overruns=88, flags=StateFlags.CALIBRATED, force_target=1.875,
           force_max=2.25, epoch=0xA5A5F00D)
INFO = Info(9, "thumb", "1.2.3", 2, Calibration(3.0, 1.1, 0.2, 1e4, 3.3),
            Limits(0.5, 0.004, 8.0, 1000.0, 2000.0), 0xCAFEF00D, 100.0, 0.05, 0xA5A5F00D)


def feed_all(r: CanReassembler, frames) -> list:
    return [r.feed(f.arbitration_id, f.data) for f in frames]


def reason(fn) -> Reject:
    with pytest.raises(ProtocolError) as ei:
        fn()
    return ei.value.reason


def test_group_sizes_and_frames():
    sizes = {Command: 4, InfoRequest: 1, State: 6, Info: 13}
    for msg in (CMD, InfoRequest(9, 1), ST, INFO):
        frames = to_frames(msg)
        assert len(frames) == sizes[type(msg)] == canmap.GROUP_FRAMES[canmap.KIND_OF[type(msg)]]
        for i, f in enumerate(frames):
            assert len(f.data) == 8 and 0 <= f.arbitration_id < 1 << 29
            cid = parse_id(f.arbitration_id)
            assert (cid.version, cid.index, cid.device_id) == (2, i, 9)


def test_commands_win_arbitration_over_states():
    assert max(f.arbitration_id for f in to_frames(CMD)) < min(
        f.arbitration_id for f in to_frames(ST))
    assert make_id(CanKind.COMMAND, 15, 15, 0xFFFF) < make_id(CanKind.STATE, 0, 0, 0)


def test_command_round_trip_within_quanta():
    (got,) = [m for m in feed_all(CanReassembler(), to_frames(CMD)) if m]
    assert got.seq == CMD.seq and got.t_host == CMD.t_host and got.mode is CommandMode.FORCE
    assert abs(got.alpha - CMD.alpha) <= canmap.ANGLE_Q / 2 + 1e-12
    assert abs(got.d - CMD.d) <= canmap.D_Q / 2 + 1e-12
    assert abs(got.ttl - CMD.ttl) <= canmap.TTL_Q / 2 + 1e-12
    assert abs(got.force_target - CMD.force_target) <= canmap.FORCE_TARGET_Q / 2 + 1e-12


angles = st.floats(-math.pi, math.pi)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1), st.floats(-1e9, 1e9), angles, angles,
       st.floats(0, 0.05), st.floats(1e-4, 10.0), st.floats(0, 50))
def test_command_round_trip_property(dev, seq, t, a, b, d, ttl, ft):
    msg = Command(dev, seq, t, a, b, d, ttl, CommandMode.POSE, ft)
    got = feed_all(CanReassembler(), to_frames(msg))[-1]
    assert got.device_id == dev and got.seq == seq and got.t_host == t
    assert abs(got.alpha - a) <= canmap.ANGLE_Q and abs(got.beta - b) <= canmap.ANGLE_Q
    assert abs(got.ttl - ttl) <= canmap.TTL_Q and got.ttl > 0
    assert abs(got.force_target - ft) <= canmap.FORCE_TARGET_Q
    # quantisation is idempotent: a decoded command re-encodes to the same frames
    assert to_frames(got) == to_frames(msg)


def test_angle_at_bound_stays_inside():
    msg = replace(CMD, alpha=math.pi, beta=-math.pi, d=0.05)
    got = feed_all(CanReassembler(), to_frames(msg))[-1]
    assert abs(got.alpha) <= ANGLE_MAX and abs(got.beta) <= ANGLE_MAX and got.d <= 0.05 + 1e-9


def test_state_counters_fill_in_over_14_states():
    r = CanReassembler()
    got = None
    for k in range(canmap.N_COUNTERS):
        got = feed_all(r, to_frames(replace(ST, seq=ST.seq + k)))[-1]
        assert got is not None
    assert got.rejected == ST.rejected
    assert (got.watchdog_trips, got.overruns) == (77, 88)
    assert abs(got.force - 1.75) < 1e-6 and got.adc_raw == -1234
    assert got.pulses_us == pytest.approx((1500.0, 1400.5, 1600.2), abs=0.051)


def test_info_and_request_are_exact():
    r = CanReassembler()
    assert feed_all(r, to_frames(INFO, tag=5))[-1] == feed_all(r, to_frames(INFO))[-1]
    got = feed_all(r, to_frames(INFO))[-1]
    assert got.name == "thumb" and got.geometry_hash == 0xCAFEF00D
    assert feed_all(r, to_frames(InfoRequest(9, 77))) == [InfoRequest(9, 77)]


def test_missing_frame_drops_group_next_group_arrives():
    r = CanReassembler()
    fr = to_frames(ST)
    r.feed(*fr[0])
    r.feed(*fr[1])
    assert reason(lambda: r.feed(*fr[3])) is Reject.BAD_LENGTH  # frame 2 lost
    assert reason(lambda: r.feed(*fr[4])) is Reject.BAD_LENGTH  # group is gone
    nxt = to_frames(replace(ST, seq=27))
    assert feed_all(r, nxt)[-1].seq == 27


def test_truncated_group_is_reported_when_the_next_starts():
    r = CanReassembler()
    fr = to_frames(CMD)
    r.feed(*fr[0])
    nxt = to_frames(replace(CMD, seq=101))
    assert reason(lambda: r.feed(*nxt[0])) is Reject.BAD_LENGTH
    assert [r.feed(*f) for f in nxt[1:]][-1].seq == 101  # the new group still completes


def test_tag_mismatch_and_repeated_frame():
    r = CanReassembler()
    a, b = to_frames(CMD), to_frames(replace(CMD, seq=101))
    r.feed(*a[0])
    assert reason(lambda: r.feed(*b[1])) is Reject.BAD_LENGTH  # other tag
    r.feed(*a[0])
    r.feed(*a[1])
    assert reason(lambda: r.feed(*a[1])) is Reject.BAD_LENGTH  # repeated


def test_seq_must_match_tag():
    fr = to_frames(CMD)
    cid = parse_id(fr[0].arbitration_id)
    forged = [canmap.CanFrame(make_id(cid.kind, cid.tag ^ 1, i, 9), f.data)
              for i, f in enumerate(fr)]
    r = CanReassembler()
    for f in forged[:-1]:
        r.feed(*f)
    assert reason(lambda: r.feed(*forged[-1])) is Reject.BAD_CRC


def test_interleaved_devices_both_decode():
    r = CanReassembler()
    a, b = to_frames(ST), to_frames(replace(ST, device_id=10, seq=5))
    out = []
    for fa, fb in zip(a, b, strict=True):
        out += [r.feed(*fa), r.feed(*fb)]
    done = [m for m in out if m is not None]
    assert [(m.device_id, m.seq) for m in done] == [(9, 26), (10, 5)]


def test_frame_level_rejections():
    r = CanReassembler()
    f = to_frames(InfoRequest(9, 1))[0]
    assert reason(lambda: r.feed(f.arbitration_id, f.data, is_extended_id=False)) is \
        Reject.BAD_TYPE
    assert reason(lambda: r.feed(f.arbitration_id, f.data[:7])) is Reject.BAD_LENGTH
    for v in (1, 3):  # the previous version (and a later one): named, never read
        bad_version = (f.arbitration_id & ~(0x7 << 26)) | (v << 26)
        assert reason(lambda b=bad_version: r.feed(b, f.data)) is Reject.BAD_VERSION
    assert reason(lambda: r.feed(make_id(CanKind.COMMAND, 0, 5, 9), bytes(8))) is \
        Reject.BAD_LENGTH  # index beyond the group
    assert reason(lambda: r.feed(f.arbitration_id, f.data[:4] + b"\x01\0\0\0")) is \
        Reject.OUT_OF_RANGE  # reserved
    assert reason(lambda: r.feed(1 << 30, bytes(8))) is Reject.BAD_TYPE


def test_out_of_range_values_in_frames():
    r = CanReassembler()
    fr = to_frames(CMD)
    data2 = bytearray(fr[2].data)
    data2[0:2] = (32000).to_bytes(2, "little", signed=True)  # 3.2 rad > pi
    r.feed(*fr[0])
    r.feed(*fr[1])
    r.feed(fr[2].arbitration_id, bytes(data2))
    assert reason(lambda: r.feed(*fr[3])) is Reject.OUT_OF_RANGE
    nan = bytearray(fr[1].data)
    nan[:] = bytes.fromhex("000000000000f87f")
    r.feed(*fr[0])
    r.feed(fr[1].arbitration_id, bytes(nan))
    r.feed(*fr[2])
    assert reason(lambda: r.feed(*fr[3])) is Reject.NOT_FINITE


def test_info_for_another_device_is_wrong_device():
    fr = to_frames(INFO)
    moved = [canmap.CanFrame((f.arbitration_id & ~0xFFFF) | 10, f.data) for f in fr]
    r = CanReassembler()
    for f in moved[:-1]:
        r.feed(*f)
    assert reason(lambda: r.feed(*moved[-1])) is Reject.WRONG_DEVICE


def test_memory_is_bounded():
    r = CanReassembler(max_groups=8, max_devices=4)
    for dev in range(100):
        r.feed(*to_frames(replace(ST, device_id=dev))[0])
        feed_all(r, to_frames(replace(ST, device_id=1000 + dev)))
    assert len(r._groups) <= 8 and len(r._counters) <= 4


def test_device_filter_matches_own_frames_only():
    flt = canmap.device_filter(9)
    for f in to_frames(ST) + to_frames(CMD):
        assert f.arbitration_id & flt["can_mask"] == flt["can_id"] & flt["can_mask"]
    other = to_frames(replace(ST, device_id=10))[0]
    assert other.arbitration_id & flt["can_mask"] != flt["can_id"] & flt["can_mask"]
    # a frame of this device in another protocol version passes (then BAD_VERSION, named)
    v1 = (to_frames(CMD)[0].arbitration_id & ~(0x7 << 26)) | (1 << 26)
    assert v1 & flt["can_mask"] == flt["can_id"] & flt["can_mask"]


def test_epoch_travels_in_command_and_state_groups():
    r = CanReassembler()
    cmd = feed_all(r, to_frames(CMD))[-1]
    st = feed_all(r, to_frames(ST))[-1]
    assert cmd.epoch == st.epoch == 0xA5A5F00D
    fr = to_frames(CMD)
    assert fr[3].data == (0xA5A5F00D).to_bytes(4, "little") + bytes(4)
    bad = fr[3].data[:4] + b"\x01\0\0\0"  # the reserved half of frame 3
    for f in fr[:3]:
        r.feed(*f)
    assert reason(lambda: r.feed(fr[3].arbitration_id, bad)) is Reject.OUT_OF_RANGE
