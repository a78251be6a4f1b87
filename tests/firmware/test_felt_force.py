"""The fingertip gets the force the thimble claims: FORCE mode over a long hold, judged against
the emulator's ground truth (its truth file, joined with the States by seq), never against the
FSR the device regulates on. The device service, its drivers, the chip emulators, servos,
platform, finger and FSR run on a simulated clock (tests/firmware/_force_rig.py); the FSR is
calibrated first, as the host's emulated services are.

The FSR's creep is set to the largest of its documented range (5 % per decade of time); the
rest of the part and the finger is drawn from the seed (seed 1: the finger moves 0.08 mm at
0.14 Hz, the hard case for the displacement reference of a stiff finger)."""

from __future__ import annotations

import dataclasses
import importlib.util
import statistics
import sys
from pathlib import Path

import pytest
from pi_thimble.protocol import Mode, ModeReason

_spec = importlib.util.spec_from_file_location("_force_rig",
                                               Path(__file__).with_name("_force_rig.py"))
_rig = importlib.util.module_from_spec(_spec)
sys.modules["_force_rig"] = _rig
_spec.loader.exec_module(_rig)

#: the goal: the true fingertip force within 5 % rms of the force asked over a 120 s hold
#: (docs/device.md, "The force estimate"; the figure is deterministic: a simulated clock)
FELT_RMS = 0.05
ASKED = 2.0


@pytest.mark.parametrize("stiffness", [250.0, 1000.0, 2000.0])
def test_the_finger_feels_the_force_asked_over_a_120_s_hold(tmp_path: Path,
                                                            stiffness: float) -> None:
    tr, truth, dev = _rig.hold_truth(tmp_path, stiffness, seed=1, hold_s=120.0, asked=ASKED,
                                     fsr_drift_per_decade=0.05)
    assert set(tr.mode) == {Mode.ACTIVE}
    rms, bias = _rig.truth_error(tr, truth, ASKED, t0=1.5)
    late_rms, late_bias = _rig.truth_error(tr, truth, ASKED, t0=100.0)
    # what the device claims: it regulates its estimate onto the set point
    claimed = statistics.mean(f for t, f in zip(tr.t, tr.force, strict=True) if t >= 1.5)
    fsr_gain = dev.observer.gain
    msg = (f"{stiffness:g} N/m: true force vs asked rms {rms:.2%}, bias {bias:+.2%} "
           f"(last 20 s: {late_rms:.2%}, {late_bias:+.2%}); the device claims {claimed:.3f} N; "
           f"its FSR reads {fsr_gain:.3f} x the estimate")
    assert claimed == pytest.approx(ASKED, rel=0.01), msg
    assert rms < FELT_RMS, msg
    assert late_rms < FELT_RMS, msg  # creep grows with the hold: the end must hold too
    assert fsr_gain > 1.08, msg  # the FSR does over-read by then: the estimate saw it


def test_a_finger_pressed_into_the_platform_still_trips_the_force_cap() -> None:
    # regulating at the cap ratio, the finger pushes 1.5 mm deeper: the FSR reads far over
    # the 4 N cap and the device retracts (SAFE/FORCE_CAP), whatever the estimate says
    cfg = _rig.rig_config(finger_stiffness_n_m=2000.0, contact_gap_m=0.0015,
                          finger_motion_m=0.0)

    def during(t, dev, emu):
        if abs(t - 3.0) < 1e-9:
            emu.physics.finger = dataclasses.replace(emu.physics.finger, contact_gap_m=0.0)
            emu.physics.step(0.0, emu.pulses_us())  # the pad force now (nothing else moved)

    tr, dev = _rig.run_force(cfg, lambda t: 10.0, 4.0, during=during, calibrated=True)
    after = [i for i, t in enumerate(tr.t) if t >= 3.0]
    assert all(tr.mode[i] == Mode.ACTIVE for i, t in enumerate(tr.t) if t < 3.0)
    tripped = next(i for i in after if tr.mode[i] == Mode.SAFE)
    assert tr.reason[tripped] == ModeReason.FORCE_CAP
    assert tr.t[tripped] - 3.0 <= 0.03, tr.t[tripped]  # the FSR's low pass: 1–2 periods
    assert min(tr.d[i] for i in after) < tr.d[after[0]] - 0.001  # it retracted


def test_an_open_fsr_during_a_force_hold_goes_to_fault_as_before() -> None:
    # a soft finger held at 2 N presses 8 mm deep: the FSR lead opens, the divider reads
    # "open" while the platform presses, FAULT/ADC_OPEN_CIRCUIT (its retries alternate with
    # ACTIVE); the lead back, the force is regulated again
    cfg = _rig.rig_config(seed=1, finger_stiffness_n_m=250.0, finger_motion_m=0.0)

    def during(t, dev, emu):
        if abs(t - 2.0) < 1e-9:
            emu.set_fault("fsr_open", True)
        if abs(t - 4.0) < 1e-9:
            emu.set_fault("fsr_open", False)

    tr, _ = _rig.run_force(cfg, lambda t: 2.0 if t >= 0.5 else 0.0, 6.0, during=during,
                           calibrated=True)
    opened = [i for i, t in enumerate(tr.t) if 2.0 <= t < 4.0]
    assert any(tr.mode[i] == Mode.FAULT and tr.reason[i] == ModeReason.ADC_OPEN_CIRCUIT
               for i in opened)
    # the open lead's first period still reads a force (the low-pass decays): one regulator
    # step deeper at most (30 mm/s for 10 ms, as before the force estimate), then it backs off
    assert max(tr.d[i] for i in opened) <= tr.d[opened[0]] + 0.0003 + 1e-9
    assert max(tr.true_force[i] for i in opened) < 2.2
    tail = [f for t, f in zip(tr.t, tr.true_force, strict=True) if t >= 5.0]
    assert statistics.mean(tail) == pytest.approx(ASKED, rel=0.08)
