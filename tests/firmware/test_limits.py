"""Limit functions: never silent, NaN-proof pulses, rate limits, ramp to the safe pose."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pi_thimble.errors import ConfigError
from pi_thimble.kinematics import PlatformGeometry, Pose, inverse_kinematics, rest_pulses
from pi_thimble.limits import (
    DeviceLimits,
    LimitReason,
    force_cap_exceeded,
    limit_pose,
    limit_pulses,
    ramp_to_safe,
    rate_limit,
    rate_limit_pose,
    round_pulses_jointly,
    safe_pose,
)

LIM = DeviceLimits()
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [1e308, -1e308, math.inf, -math.inf, math.nan, 0.0, -0.0, 5e-324])


def test_inside_workspace_untouched():
    r = limit_pose(0.1, -0.2, 0.003, LIM)
    assert not r.saturated and r.reasons == () and not r.rejected
    assert r.pose == Pose(0.1, -0.2, 0.003)


def test_tilt_scaled_radially_and_reported():
    r = limit_pose(0.6, 0.6, 0.001, LIM)
    assert r.saturated and LimitReason.TILT in r.reasons
    assert math.hypot(r.alpha, r.beta) <= LIM.tilt_max_rad
    assert math.hypot(r.alpha, r.beta) == pytest.approx(LIM.tilt_max_rad)
    assert r.alpha == pytest.approx(r.beta)  # direction kept
    assert r.d == 0.001


@pytest.mark.parametrize("d,reason,expect", [(-0.001, LimitReason.D_LOW, 0.0),
                                             (0.02, LimitReason.D_HIGH, LIM.d_max_m)])
def test_d_clipped_and_reported(d, reason, expect):
    r = limit_pose(0.0, 0.0, d, LIM)
    assert r.saturated and r.reasons == (reason,) and r.d == expect


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("slot", [0, 1, 2])
def test_non_finite_rejected_without_value(bad, slot):
    args = [0.0, 0.0, 0.001]
    args[slot] = bad
    r = limit_pose(*args, LIM)
    assert r.rejected and r.reasons == (LimitReason.NOT_FINITE,)
    assert r.alpha is None and r.beta is None and r.d is None
    with pytest.raises(ValueError):
        _ = r.pose


@settings(max_examples=300, deadline=None)
@given(a=ANY_FLOAT, b=ANY_FLOAT, d=ANY_FLOAT)
def test_limit_pose_property(a, b, d):
    r = limit_pose(a, b, d, LIM)
    if r.rejected:
        assert not all(math.isfinite(v) for v in (a, b, d))
        return
    assert math.hypot(r.alpha, r.beta) <= LIM.tilt_max_rad
    assert 0.0 <= r.d <= LIM.d_max_m
    assert r.saturated == ((r.alpha, r.beta, r.d) != (a, b, d))


@settings(max_examples=500, deadline=None)
@given(pulses=st.lists(ANY_FLOAT, min_size=3, max_size=3),
       lo=st.floats(500.0, 1500.0), width=st.floats(1.0, 1000.0),
       fallback=st.none() | st.lists(ANY_FLOAT, min_size=3, max_size=3))
def test_no_pulse_leaves_its_bounds(pulses, lo, width, fallback):
    hi = lo + width
    r = limit_pulses(pulses, lo, hi, fallback)
    assert len(r.pulses_us) == 3
    for p in r.pulses_us:
        assert isinstance(p, float) and lo <= p <= hi
    changed = any(not (lo <= p <= hi) for p in pulses)  # NaN compares False → changed
    assert r.saturated == changed


@settings(max_examples=300, deadline=None)
@given(alpha=ANY_FLOAT, beta=ANY_FLOAT, d=ANY_FLOAT)
def test_any_command_through_limits_and_ik_gives_bounded_pulses(alpha, beta, d):
    """The device's path: limit_pose → IK → limit_pulses, for any input at all."""
    g = PlatformGeometry()
    r = limit_pose(alpha, beta, d, LIM)
    pose = safe_pose() if r.rejected else r.pose
    ik = inverse_kinematics(g, *pose)
    out = limit_pulses(ik.pulses_us, LIM.pulse_min_us, LIM.pulse_max_us,
                       fallback=rest_pulses(g))
    assert all(LIM.pulse_min_us <= p <= LIM.pulse_max_us for p in out.pulses_us)
    assert not out.saturated  # the default geometry's workspace fits the band


def test_limit_pulses_reasons_and_fallback():
    r = limit_pulses([math.nan, 3000.0, -math.inf], 1000.0, 2000.0, fallback=[1234.0, 0, 0])
    assert r.pulses_us == (1234.0, 2000.0, 1000.0)
    assert set(r.reasons) == {LimitReason.PULSE_NOT_FINITE, LimitReason.PULSE_HIGH,
                              LimitReason.PULSE_LOW}
    assert limit_pulses([math.nan] * 3, 1000.0, 2000.0).pulses_us == (1500.0,) * 3
    assert limit_pulses(["x", None, 1500], 1000.0, 2000.0).pulses_us == (1500.0,) * 3
    with pytest.raises(ConfigError):
        limit_pulses([1500.0] * 3, 2000.0, 1000.0)
    with pytest.raises(ConfigError):
        limit_pulses([1500.0] * 3, math.nan, 1000.0)


def test_rate_limit():
    assert rate_limit(0.0, 1.0, 2.0, 0.1) == (pytest.approx(0.2), True)
    assert rate_limit(0.0, -1.0, 2.0, 0.1) == (pytest.approx(-0.2), True)
    assert rate_limit(0.0, 0.1, 2.0, 0.1) == (0.1, False)
    assert rate_limit(0.5, math.nan, 2.0, 0.1) == (0.5, True)
    assert rate_limit(math.nan, 0.3, 2.0, 0.1) == (0.3, False)


@settings(max_examples=200, deadline=None)
@given(prev=st.floats(-10, 10), target=st.floats(-10, 10), rate=st.floats(0, 100),
       dt=st.floats(0, 0.1))
def test_rate_limit_holds(prev, target, rate, dt):
    v, limited = rate_limit(prev, target, rate, dt)
    assert abs(v - prev) <= rate * dt * (1 + 1e-12) + 1e-15
    assert limited == (v != target)


def test_rate_limit_pose_reports_axes():
    r = rate_limit_pose(Pose(0, 0, 0), Pose(0.5, 0.0, 0.0001), LIM, 0.01)
    assert r.reasons == (LimitReason.RATE_TILT,)
    assert r.alpha == pytest.approx(LIM.max_tilt_rate_rad_s * 0.01)
    assert r.d == 0.0001


def test_force_cap():
    assert not force_cap_exceeded(1.0, 4.0)
    assert force_cap_exceeded(4.1, 4.0)
    assert force_cap_exceeded(math.nan, 4.0)
    assert force_cap_exceeded(math.inf, 4.0)


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.02])
def test_ramp_reaches_safe_within_100ms_from_whole_workspace(dt):
    worst = 0.0
    for ang in np.linspace(0, 2 * math.pi, 16, endpoint=False):
        for t in (0.0, LIM.tilt_max_rad / 2, LIM.tilt_max_rad):
            for d in (0.0, LIM.d_max_m / 3, LIM.d_max_m):
                pose = Pose(t * math.cos(ang), t * math.sin(ang), d)
                elapsed = 0.0
                done = pose == safe_pose()
                while not done:
                    prev = pose
                    pose, done = ramp_to_safe(pose, dt)
                    elapsed += dt
                    # a ramp step never moves away from safe, and d never goes negative
                    assert abs(pose.alpha) <= abs(prev.alpha) and pose.d >= 0.0
                    assert elapsed < 1.0
                worst = max(worst, elapsed)
    # the 80 ms ramp time, inside the 100 ms of docs/device.md's safety rules
    assert worst <= 0.08 + 1e-6


def test_ramp_non_finite_goes_safe_at_once():
    assert ramp_to_safe(Pose(math.nan, 0.0, 0.0), 0.01) == (safe_pose(), True)


@pytest.mark.parametrize("kw,field", [
    ({"tilt_max_rad": 1.0}, "limits.tilt_max_rad"),
    ({"d_max_m": -0.001}, "limits.d_max_m"),
    ({"force_cap_n": math.nan}, "limits.force_cap_n"),
    ({"pulse_min_us": 400.0}, "limits.pulse_min_us"),
    ({"pulse_max_us": 2600.0}, "limits.pulse_max_us"),
    ({"pulse_min_us": 1600.0, "pulse_max_us": 1500.0}, "limits.pulse_max_us"),
    ({"max_tilt_rate_rad_s": 0.0}, "limits.max_tilt_rate_rad_s"),
    ({"max_d_rate_m_s": math.inf}, "limits.max_d_rate_m_s"),
])
def test_device_limits_validation(kw, field):
    with pytest.raises(ConfigError) as exc:
        DeviceLimits(**kw)
    assert exc.value.field == field


def test_device_limits_wide_band_allowed():
    lim = DeviceLimits(pulse_min_us=500.0, pulse_max_us=2500.0)
    assert lim.pulse_max_us - lim.pulse_min_us == 2000.0


PCA_STEP = 122 / 25.0  # one PCA9685 count at 50 Hz [µs]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(1000.0, 2000.0), min_size=3, max_size=3))
def test_pulses_rounded_jointly_keep_their_sum_and_stay_within_a_step(ps: list[float]) -> None:
    p = (ps[0], ps[1], ps[2])
    out = round_pulses_jointly(p, PCA_STEP, 1000.0, 2000.0)
    for q, r in zip(p, out, strict=True):
        assert abs(q - r) < PCA_STEP + 1e-9 and 1000.0 <= r <= 2000.0
        assert abs(r / PCA_STEP - round(r / PCA_STEP)) < 1e-9  # on the chip's grid
    if all(1000.0 + PCA_STEP <= q <= 2000.0 - PCA_STEP for q in p):  # no bound in the way
        assert abs(sum(out) - sum(p)) <= PCA_STEP / 2 + 1e-9


def test_a_level_platform_moves_in_thirds_of_a_count() -> None:
    base = 300 * PCA_STEP
    sums = {round(sum(round_pulses_jointly((base + x,) * 3, PCA_STEP, 1000.0, 2000.0)), 6)
            for x in np.linspace(0.0, PCA_STEP, 25)}
    assert len(sums) == 4  # 0, 1, 2, 3 channels one count up: a third of a count each
    assert round_pulses_jointly((1500.3, 1500.3, 1500.3), 0.0, 1000.0, 2000.0) == (1500.3,) * 3
