"""The device service in its own process over the emulator, driven by a real Zenoh host peer.

Timing bounds are the requirement's (SAFE within 100 ms after commands stop) measured on the
device's own timestamps (t_device is CLOCK_MONOTONIC, the same clock as the test's
time.monotonic on one machine), so host-side scheduling delays do not count; everything else
has wide margins.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time

import pytest
from pi_thimble import kinematics, limits
from pi_thimble.protocol import (
    COMMAND_LAYOUT,
    HEADER,
    MAGIC,
    PROTOCOL_VERSION,
    Mode,
    ModeReason,
    MsgType,
    Reject,
    StateFlags,
)

pytestmark = pytest.mark.timeout(120)

WATCHDOG_S = 0.05
SAFE_RAMP_S = 0.03  # [safety] safe_ramp_s, the shipped default
SAFE_PULSES = limits.limit_pulses(
    kinematics.rest_pulses(kinematics.PlatformGeometry()).tolist(), 1000.0, 2000.0).pulses_us
PRESS = dict(alpha=0.0, beta=0.0, d=0.003)  # 2.5 mm beyond the 0.5 mm contact gap: ≈ 1.25 N


def _settled(svc, key: str, value: float, tol: float, timeout: float = 5.0) -> dict:
    """Poll the emulator's status until ``key`` is within ``tol`` of ``value``."""
    deadline = time.monotonic() + timeout
    while True:
        phys = svc.status()
        if abs(phys[key] - value) <= tol or time.monotonic() > deadline:
            return phys
        time.sleep(0.05)


def _safe(st) -> bool:
    return st.d == 0.0 and all(abs(p - q) < 0.01 for p, q in zip(st.pulses_us, SAFE_PULSES,
                                                                 strict=True))


def test_state_at_configured_rate(service_factory, host_factory) -> None:
    svc = service_factory(loop_hz=50.0)
    host = host_factory(svc)
    t0 = time.monotonic()
    time.sleep(2.0)
    sts = [st for t, st in host.snapshot() if t >= t0]
    assert svc.alive()
    # device-side period from its own timestamps; count with a wide margin
    span = sts[-1].t_device - sts[0].t_device
    rate = (len(sts) - 1) / span
    assert 40.0 <= rate <= 60.0, rate
    dts = [b.t_device - a.t_device for a, b in zip(sts, sts[1:], strict=False)]
    assert statistics.median(dts) == pytest.approx(0.02, abs=0.002)
    seqs = [st.seq for st in sts]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    st = sts[-1]
    assert st.device_id == svc.device_id
    assert (st.mode, st.reason) == (Mode.INIT, ModeReason.STARTUP)
    assert _safe(st)
    assert not st.flags & StateFlags.CALIBRATED  # no calibration file: nominal curve


def test_commands_applied_and_force_follows(service_factory, host_factory) -> None:
    svc = service_factory()
    host = host_factory(svc)
    with host.hold(alpha=0.1, beta=-0.05, d=0.003):
        st = host.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.d - 0.003) < 1e-6
                           and abs(s.alpha - 0.1) < 1e-6, timeout=5.0)
        assert st.reason == ModeReason.NONE
        # the emulated platform follows (servo speed limit: give it time), the force appears
        host.wait_for(lambda s: s.force > 0.6, timeout=5.0)
        phys = _settled(svc, "d", 0.003, 3e-4)
        time.sleep(0.1)
        assert phys["d"] == pytest.approx(0.003, abs=3e-4)
        assert phys["alpha"] == pytest.approx(0.1, abs=0.02)
        assert phys["beta"] == pytest.approx(-0.05, abs=0.02)
        st = host.latest()
        assert st is not None and st.mode == Mode.ACTIVE
        # measured (nominal calibration) within ±25 % of the emulated true force
        assert st.force == pytest.approx(phys["force_n"], rel=0.25)
        ik = kinematics.inverse_kinematics(kinematics.PlatformGeometry(), 0.1, -0.05, 0.003)
        assert st.pulses_us == pytest.approx(tuple(ik.pulses_us), abs=0.01)
    with host.hold(d=0.0):
        host.wait_for(lambda s: s.d == 0.0 and s.force == 0.0, timeout=5.0)
    assert svc.alive()


def test_force_mode_regulates_the_finger_force(service_factory, host_factory) -> None:
    """A FORCE command: the device integrates d until its FSR reads the set point."""
    from pi_thimble.protocol import CommandMode

    svc = service_factory()
    host = host_factory(svc)
    with host.hold(mode=CommandMode.FORCE, force_target=1.0):
        st = host.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.force - 1.0) < 0.15,
                           timeout=10.0)
        assert 0.0 < st.d <= limits.DeviceLimits().d_max_m
        time.sleep(0.5)
        st = host.latest()
        assert st is not None and st.mode == Mode.ACTIVE
        assert st.force == pytest.approx(1.0, abs=0.2)
    assert svc.alive()


def test_safe_within_100ms_after_commands_stop_and_active_again(service_factory,
                                                                 host_factory) -> None:
    # the shipped defaults: watchdog 50 ms, safe ramp 30 ms: SAFE at 50 ms and the safe pose
    # commanded at 80 ms after the last command's arrival, shown by the State of the next
    # 10 ms period (docs/device.md): ≤ 90 ms, inside the 100 ms rule with 10 ms to spare
    svc = service_factory(watchdog_s=WATCHDOG_S, safe_ramp_s=SAFE_RAMP_S)
    host = host_factory(svc)
    with host.hold(alpha=0.2, d=0.004) as cmdr:
        host.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.d - 0.004) < 1e-6, timeout=5.0)
        time.sleep(0.3)
    last = cmdr.last
    assert last is not None
    t_stop = time.monotonic()
    first_safe = host.wait_for(lambda s: s.mode == Mode.SAFE, timeout=2.0, since=t_stop - 1.0)
    # the safe pose reached in that SAFE (not the INIT State of the start, also at rest)
    at_rest = host.wait_for(lambda s: s.mode == Mode.SAFE and _safe(s)
                            and s.t_device >= first_safe.t_device, timeout=2.0,
                            since=t_stop - 1.0)
    assert first_safe.reason == ModeReason.WATCHDOG
    assert first_safe.watchdog_trips >= 1
    # device timestamps, against the host's send time of the last command (same clock; the
    # send is before the arrival, so the intervals are, if anything, longer than the device's)
    safe_ms = 1e3 * (first_safe.t_device - last.t_host)
    at_rest_ms = 1e3 * (at_rest.t_device - last.t_host)
    assert safe_ms <= 100.0, f"SAFE {safe_ms:.1f} ms after the last command (rule: 100 ms)"
    assert at_rest_ms <= 100.0, \
        f"at the safe pose {at_rest_ms:.1f} ms after the last command (rule: 100 ms)"
    # not before the watchdog time (minus one loop period of slack for the arrival)
    assert safe_ms >= 1e3 * WATCHDOG_S - 11.0, f"SAFE after {safe_ms:.1f} ms: before the watchdog"
    # and commands resume → ACTIVE again
    t_resume = time.monotonic()
    with host.hold(d=0.002):
        st = host.wait_for(lambda s: s.mode == Mode.ACTIVE, timeout=3.0, since=t_resume)
    assert st.reason == ModeReason.NONE
    assert svc.alive()


def test_force_cap_retracts_and_reports(service_factory, host_factory) -> None:
    svc = service_factory(force_cap_n=1.0)
    host = host_factory(svc)
    with host.hold(d=0.005):  # ≈ 2.25 N on the emulated finger: above the 1.0 N cap
        st = host.wait_for(lambda s: s.reason == ModeReason.FORCE_CAP, timeout=5.0)
        assert st.mode == Mode.SAFE
        assert st.flags & StateFlags.FORCE_CAP_HIT
        host.wait_for(_safe, timeout=2.0)
        assert svc.alive()
    assert svc.alive()


def _raw_command(device_id: int, seq: int, *, alpha: float = 0.0, d: float = 0.001,
                 ttl: float = 1.0, epoch: int = 0) -> bytes:
    body = COMMAND_LAYOUT.pack(device_id, 0, 0, seq, time.monotonic(), alpha, 0.0, d, ttl, 0.0,
                               epoch)
    return HEADER.pack(MAGIC, PROTOCOL_VERSION, MsgType.COMMAND, len(body)) + body


def test_bad_commands_rejected_counted_never_applied(service_factory, host_factory) -> None:
    svc = service_factory(watchdog_s=0.2)  # a stalled test process must not trip it
    host = host_factory(svc)
    dev = svc.device_id
    with host.hold(d=0.002) as cmdr:
        host.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.d - 0.002) < 1e-6)
        time.sleep(0.2)  # a few more good commands: sequence numbers to be stale against
        t_bad = time.monotonic()
        before = host.latest().rejected  # type: ignore[union-attr]
        good_seq = cmdr.last.seq  # type: ignore[union-attr]
        host.put_raw(_raw_command(dev, good_seq + 10_000, alpha=math.nan))
        host.put_raw(_raw_command(dev, good_seq + 10_001, d=math.inf))
        host.put_raw(_raw_command(dev, good_seq + 10_002, d=0.2))  # beyond the protocol range
        host.put_raw(_raw_command(dev + 1, good_seq + 10_003))  # another device's id
        host.put_raw(b"\x00\x01garbage")
        host.put_raw(_raw_command(dev, good_seq + 10_004)[:-3])  # truncated
        # duplicate and stale sequence numbers, otherwise valid, while good commands flow
        last = cmdr.last
        assert last is not None and last.seq > 3
        host.link.send(dataclasses.replace(last, d=0.004))  # same seq: duplicate
        host.link.send(dataclasses.replace(last, seq=last.seq - 3, d=0.004))  # stale

        def counted(s) -> bool:
            # the raw frames go out with the session's default priority, the duplicate and
            # the stale one on the command publisher's REAL_TIME queue: they may overtake the
            # raw ones, so wait until every rejection is counted, in whatever order
            d = {r.name: s.rejected[r] - before[r] for r in Reject}
            return (d["NOT_FINITE"] >= 2 and d["OUT_OF_RANGE"] >= 1 and d["WRONG_DEVICE"] >= 1
                    and d["BAD_MAGIC"] + d["BAD_LENGTH"] >= 2 and d["DUPLICATE"] >= 1
                    and d["STALE"] >= 1)

        try:
            st = host.wait_for(counted, timeout=10.0)
        except AssertionError:
            st = host.latest()  # the assertions below say which count is missing
        time.sleep(0.2)
        after = [s for t, s in host.snapshot() if t >= t_bad]
    assert st is not None
    diff = {r.name: st.rejected[r] - before[r] for r in Reject}
    assert diff["NOT_FINITE"] >= 2, diff
    assert diff["OUT_OF_RANGE"] >= 1, diff
    assert diff["WRONG_DEVICE"] >= 1, diff
    assert diff["BAD_MAGIC"] + diff["BAD_LENGTH"] >= 2, diff
    assert diff["DUPLICATE"] >= 1 and diff["STALE"] >= 1, diff
    # none of the bad ones was ever applied: no tilt, never deeper than the good 2 mm
    assert after and all(s.alpha == 0.0 and s.d <= 0.002 + 1e-6 for s in after)
    assert all(s.mode != Mode.FAULT for s in after)
    assert sum(abs(s.d - 0.002) < 1e-6 for s in after) >= 0.8 * len(after)
    assert svc.alive()


def test_info_request(service_factory, host_factory) -> None:
    svc = service_factory()
    host = host_factory(svc)
    info = host.link.request_info(timeout=5.0)
    assert info is not None
    assert info.device_id == svc.device_id and info.name == "hil"
    assert info.protocol_version == PROTOCOL_VERSION
    assert info.rate_hz == 100.0 and info.watchdog_s == pytest.approx(0.05)
    assert info.geometry_hash == kinematics.geometry_hash(kinematics.PlatformGeometry())
    assert info.limits.force_cap == pytest.approx(1.8)


def test_sigterm_goes_to_safe_pose_then_exits_zero(service_factory, host_factory) -> None:
    svc = service_factory()
    host = host_factory(svc)
    with host.hold(alpha=0.15, d=0.003):
        host.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.d - 0.003) < 1e-6)
        t_term = time.monotonic()
        rc = svc.stop(timeout=10.0)
    assert rc == 0, svc.log()
    after = [st for t, st in host.snapshot() if t >= t_term]
    shutdown = [st for st in after if st.reason == ModeReason.SHUTDOWN]
    assert shutdown, f"no SHUTDOWN state; last {after[-1:]}"
    assert all(st.mode == Mode.SAFE for st in shutdown)
    assert _safe(shutdown[-2])  # the safe pose reached, then the release shown:
    assert shutdown[-1].pulses_us == (0.0, 0.0, 0.0)  # the last State has pulses 0
    assert "servos released" in svc.log()


# ----------------------------------------------------------------------------- faults

# switch → (mode, reason) while the platform is commanded to press (docs/device.md). "steady":
# the mode holds while the fault lasts; "probing": FAULT alternates with retries (ACTIVE
# presses that find the divider still open), retried with backoff.
FAULT_TABLE = [
    ({"bus_error": True}, Mode.FAULT, ModeReason.BUS_ERROR, "steady"),
    ({"fsr_open": True}, Mode.FAULT, ModeReason.ADC_OPEN_CIRCUIT, "probing"),
    ({"finger_removed": True}, Mode.FAULT, ModeReason.ADC_OPEN_CIRCUIT, "probing"),
    ({"stuck_servo": 1}, Mode.ACTIVE, ModeReason.NONE, "steady"),
    ({"extra_noise": 0.05}, Mode.ACTIVE, ModeReason.NONE, "steady"),
]
ALLOWED_WHILE_PROBING = {(Mode.FAULT, ModeReason.ADC_OPEN_CIRCUIT), (Mode.ACTIVE, ModeReason.NONE),
                         (Mode.SAFE, ModeReason.WATCHDOG)}


def test_each_fault_switch_gives_its_mode_and_reason_and_recovers(service_factory,
                                                                   host_factory) -> None:
    svc = service_factory(watchdog_s=0.2)  # a stalled test process must not look like a fault
    host = host_factory(svc)
    with host.hold(**PRESS):
        host.wait_for(lambda s: s.mode == Mode.ACTIVE and s.force > 0.6, timeout=8.0)
        for switches, mode, reason, kind in FAULT_TABLE:
            t0 = time.monotonic()
            svc.set_faults(**switches)
            if mode == Mode.FAULT:
                st = host.wait_for(lambda s, m=mode: s.mode == m, timeout=5.0, since=t0)
                assert st.reason == reason, (switches, st)
                t_fault = time.monotonic()
                time.sleep(1.5)  # FAULT keeps publishing and retrying; no crash
                window = [s for t, s in host.snapshot() if t >= t_fault]
                seen = {(s.mode, s.reason) for s in window}
                if kind == "steady":
                    assert seen == {(mode, reason)}, (switches, seen)
                else:
                    assert (mode, reason) in seen and seen <= ALLOWED_WHILE_PROBING, \
                        (switches, seen)
                    # retried: the FAULT is entered again after each failed probe
                    entries = sum(a.mode != Mode.FAULT and b.mode == Mode.FAULT
                                  for a, b in zip(window, window[1:], strict=False))
                    assert entries >= 1, (switches, seen)
            else:
                time.sleep(1.0)
                recent = [s for t, s in host.snapshot() if t >= t0 + 0.3]
                # (a watchdog SAFE from a stalled test process is tolerated, never a FAULT)
                modes = {(s.mode, s.reason) for s in recent}
                assert recent and modes <= {(mode, reason), (Mode.SAFE, ModeReason.WATCHDOG)}, \
                    (switches, modes)
                n_ok = sum((s.mode, s.reason) == (mode, reason) for s in recent)
                assert n_ok >= 0.8 * len(recent), (switches, n_ok, len(recent))
            if "stuck_servo" in switches:
                assert svc.status()["faults"]["stuck_servo"] == 1
            assert svc.alive(), svc.log()
            # clear: the service recovers without a restart (pressing, force back)
            t1 = time.monotonic()
            svc.set_faults()
            host.wait_for(lambda s: s.mode == Mode.ACTIVE and s.force > 0.6, timeout=10.0,
                          since=t1)
            assert svc.alive(), svc.log()
    assert "Traceback" not in svc.log()


@pytest.mark.parametrize(("chip", "driver"), [("ads1115", "maestro"), ("mcp3008", "lgpio")])
def test_other_chips_in_the_loop(service_factory, host_factory, chip: str, driver: str) -> None:
    svc = service_factory(extra=f'[hardware.adc]\nchip = "{chip}"\n'
                                f'[hardware.servos]\ndriver = "{driver}"\n')
    host = host_factory(svc)
    with host.hold(**PRESS):
        host.wait_for(lambda s: s.mode == Mode.ACTIVE and s.force > 0.6, timeout=8.0)
        assert _settled(svc, "d", 0.003, 3e-4)["d"] == pytest.approx(0.003, abs=3e-4)
    assert svc.stop() == 0, svc.log()
