"""Thimble physics: servo response, platform pose, finger spring, FSR 400 model, and the whole
chain read back through the firmware's FSR pipeline and calibration."""

import math

import numpy as np
import pytest
from pi_thimble.calibration import CalibrationSession
from pi_thimble.emulator.physics import (
    FingerParams,
    FsrParams,
    ServoModel,
    ServoParams,
    ThimblePhysics,
    quantize_ads1115,
    quantize_mcp3008,
)
from pi_thimble.fsr import FsrStatus, force_from_counts, oversample
from pi_thimble.kinematics import PlatformGeometry, inverse_kinematics, rest_pulses

DT = 0.01


def settle(ph, pose, seconds=0.4):
    pulses = inverse_kinematics(ph.geometry, *pose).pulses_us
    for _ in range(round(seconds / DT)):
        ph.step(DT, pulses)
    return pulses


def calibrate(ph, weights_kg=(0.05, 0.1, 0.2, 0.3), adc="mcp3008"):
    """Known-weight presses on the emulated FSR through the calibration procedure."""
    s = CalibrationSession(weights_kg=weights_kg, samples_per_step=32, unit_serial="emu")
    while not s.done:
        ph.set_known_force(0.0)  # lift the previous weight: every step is a fresh press
        ph.set_known_force(s.known_force_n)
        s.begin_step()
        while not s.step_complete:
            v = ph.adc_voltage()
            if adc == "mcp3008":
                v = quantize_mcp3008(v) * 3.3 / 1024
            else:
                v = quantize_ads1115(v) * 4.096 / 32768
            s.add_reading(v)
        s.end_step()
    ph.set_known_force(None)
    return s.finish(fitted_at="test")


# -- servos ---------------------------------------------------------------------------------

def make_servo(**kw):
    return ServoModel(ServoParams(**kw), center_us=1500.0, rad_per_us=math.radians(0.09),
                      initial_pulse_us=1500.0)


def test_servo_speed_limit_60deg_in_100ms():
    s = make_servo()
    s.set_pulse(1500.0 + 60.0 / 0.09)  # +60°
    s.step(0.0)  # the frame boundary at t = 0 latches the pulse
    s.step(0.05)
    assert math.degrees(s.angle_rad) == pytest.approx(30.0, rel=1e-6)
    s.step(0.06)
    assert math.degrees(s.angle_rad) == pytest.approx(60.0)


def test_servo_pulse_takes_effect_at_frame_boundary():
    s = make_servo()
    s.step(0.001)  # t = 0 frame passed with no new pulse
    s.set_pulse(1700.0)
    s.step(0.018)  # t = 0.019: still before the next frame at 0.02
    assert s.angle_rad == 0.0
    s.step(0.002)  # crosses t = 0.02
    assert s.target_pulse_us == 1700.0 and s.angle_rad > 0.0


def test_servo_deadband_and_stuck():
    s = make_servo(deadband_us=3.0)
    s.set_pulse(1502.0)
    s.step(0.1)
    assert s.target_pulse_us == 1500.0  # inside the deadband
    s.set_pulse(1505.0)
    s.step(0.1)
    assert s.pulse_equivalent_us == pytest.approx(1505.0)
    s.stuck = True
    s.set_pulse(1800.0)
    s.step(0.2)
    assert s.pulse_equivalent_us == pytest.approx(1505.0)


# -- platform and finger ----------------------------------------------------------------------

@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.003), (0.3, -0.2, 0.002), (-0.4, 0.2, 0.004)])
def test_platform_follows_commanded_pose(pose):
    ph = ThimblePhysics(seed=0)
    settle(ph, pose)
    assert ph.fk_converged
    assert ph.pose.alpha == pytest.approx(pose[0], abs=2e-3)  # within the servo deadband
    assert ph.pose.beta == pytest.approx(pose[1], abs=2e-3)
    assert ph.pose.d == pytest.approx(pose[2], abs=5e-5)
    expect = 500.0 * max(0.0, ph.pose.d - 0.0005)
    assert ph.force_n == pytest.approx(expect)


def test_initial_state_is_rest_and_no_force():
    ph = ThimblePhysics(seed=0)
    ph.step(DT, rest_pulses(ph.geometry))
    assert ph.pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert ph.force_n == 0.0
    assert ph.adc_voltage() < 0.01  # unloaded FSR: > 10 MΩ


# -- the FSR model --------------------------------------------------------------------------

def test_seeded_reproducible_and_spread_bounded():
    a, b = ThimblePhysics(seed=5), ThimblePhysics(seed=5)
    assert a.true_params == b.true_params
    a.set_known_force(1.0)
    b.set_known_force(1.0)
    assert [a.adc_voltage() for _ in range(5)] == [b.adc_voltage() for _ in range(5)]
    ks = [ThimblePhysics(seed=s).true_params.k_ohm for s in range(30)]
    assert len(set(ks)) == 30
    assert all(abs(k / 1e4 - 1) <= 0.06 for k in ks)


def test_break_force_and_open_ish_below():
    ph = ThimblePhysics(seed=2)
    ph.set_known_force(0.15)
    assert ph.fsr_resistance() == ph.true_params.r_open_ohm
    ph.set_known_force(0.25)
    assert ph.fsr_resistance() < 1e5


def test_hysteresis_unloading_reads_high():
    # loaded and unloaded through the platform (a calibration weight is a placement of its
    # own: a fresh press each); no creep, so the ratio is the hysteresis and the two presses'
    # repeatability
    ph = ThimblePhysics(seed=3, fsr_params=FsrParams(drift_per_decade=0.0))
    gap = FingerParams().contact_gap_m
    for d in np.linspace(0.0, gap + 0.006, 31):  # up to 3 N on the 500 N/m pad
        settle(ph, (0.0, 0.0, float(d)), seconds=0.05)
    settle(ph, (0.0, 0.0, gap + 0.003))  # coming down to 1.5 N
    assert ph.force_n == pytest.approx(1.5, rel=1e-3)
    r_down = ph.fsr_resistance()
    settle(ph, (0.0, 0.0, 0.0))  # released: the next press is a fresh one
    for d in np.linspace(0.0, gap + 0.003, 16):
        settle(ph, (0.0, 0.0, float(d)), seconds=0.05)
    r_up = ph.fsr_resistance()
    ratio = r_up / r_down  # conductance ratio unloading/loading, press factors aside
    assert 1.05 < ratio < 1.15


def test_each_calibration_weight_is_a_fresh_press():
    ph = ThimblePhysics(seed=3)
    ph.set_known_force(1.0)
    g1 = 1.0 / ph.fsr_resistance()
    ph.set_known_force(1.0)  # the same weight still resting: the same press
    assert 1.0 / ph.fsr_resistance() == g1
    draws = set()
    for f in (0.5, 1.0, 2.0, 3.0, 5.0):  # as `pi-thimble calibrate` places them
        ph.set_known_force(f)
        draws.add(round(1.0 / ph.fsr_resistance() * ph.true_params.k_ohm / f**ph.true_params.m,
                        9))
    assert len(draws) == 5  # each placement has its own repeatability draw


def test_creep_under_held_load():
    ph = ThimblePhysics(seed=6)
    pulses = settle(ph, (0.0, 0.0, 0.003), seconds=0.2)
    r0 = ph.fsr_resistance()
    for _ in range(round(9.0 / DT)):  # hold ~9 s: one decade of seconds later
        ph.step(DT, pulses)
    assert r0 / ph.fsr_resistance() == pytest.approx(1.0 + 0.02 * (1.0 - math.log10(1.2)),
                                                     rel=2e-3)


def test_faults():
    ph = ThimblePhysics(seed=4)
    settle(ph, (0.0, 0.0, 0.004))
    assert ph.force_n > 1.0 and ph.adc_voltage() > 1.0
    ph.set_fault("fsr_open", True)
    assert ph.adc_voltage() == 0.0
    ph.set_fault("fsr_open", False)
    quiet = np.std([ph.adc_voltage() for _ in range(200)])
    ph.set_fault("extra_noise", 0.05)
    noisy = np.std([ph.adc_voltage() for _ in range(200)])
    assert noisy > 5 * quiet and noisy == pytest.approx(0.05, rel=0.3)
    ph.set_fault("extra_noise", 0.0)
    ph.set_fault("finger_removed", True)
    assert ph.force_n == 0.0
    ph.set_fault("finger_removed", False)
    ph.set_fault("stuck_servo", 1)
    settle(ph, (0.3, 0.0, 0.004))
    assert abs(ph.pose.alpha - 0.3) > 0.05  # one wire does not follow
    with pytest.raises(ValueError):
        ph.set_fault("melted", True)


# -- calibration against the truth, and a commanded press read back ---------------------------

@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("adc", ["mcp3008", "ads1115"])
def test_calibration_recovers_emulated_constants(seed, adc):
    ph = ThimblePhysics(seed=seed)
    cal = calibrate(ph, adc=adc)
    truth = ph.true_params
    assert cal.n == pytest.approx(truth.n, rel=0.05)
    # The force curve over the calibrated range, within the part's repeatability (±2 %).
    for f in (0.5, 1.0, 2.0, 3.0):
        g = f**truth.m / truth.k_ohm  # the part's loading-branch conductance at f
        assert cal.a * g**cal.n == pytest.approx(f, rel=0.03)
    assert cal.rms_rel_error < 0.02


@pytest.mark.parametrize("adc,bits,vref,quant", [
    ("mcp3008", 10, 3.3, quantize_mcp3008),
    ("ads1115", 15, 4.096, quantize_ads1115),
])
def test_commanded_press_reads_back_expected_force(adc, bits, vref, quant):
    # the finger this test sets (not the emulator's default): 700 N/m beyond 0.8 mm, still
    k, gap = 700.0, 0.0008
    ph = ThimblePhysics(seed=11, finger=FingerParams(stiffness_n_m=k, contact_gap_m=gap))
    cal = calibrate(ph, weights_kg=(0.05, 0.1, 0.2, 0.3), adc=adc)
    settle(ph, (0.0, 0.0, 0.0))
    for d in (0.0015, 0.0025, 0.0035, 0.0045):
        settle(ph, (0.1, -0.1, d))
        expected = k * (d - gap)  # Hooke's law for the pad the test set
        counts = [quant(ph.adc_voltage(), vref) for _ in range(8)]
        reading = force_from_counts(oversample(counts), cal, vref, bits)
        assert reading.status == FsrStatus.OK
        tol = max(0.05, 3 * cal.rms_rel_error + 0.04)  # calibration tolerance + one press
        assert reading.force_n == pytest.approx(expected, rel=tol, abs=0.01)


def test_mirrored_geometry_works_end_to_end():
    g = PlatformGeometry(direction=(-1, 1, -1))
    ph = ThimblePhysics(g, seed=0)
    settle(ph, (0.2, 0.1, 0.003))
    assert ph.pose.alpha == pytest.approx(0.2, abs=2e-3)
    assert ph.pose.d == pytest.approx(0.003, abs=5e-5)
