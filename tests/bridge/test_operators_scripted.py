"""The scripted pick-and-place operator: phases, smoothness, tremor, squeeze regulation."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from host.operators import OperatorConfigError, is_stale
from host.operators.scripted import (
    DONE,
    PHASES,
    ScriptedOperator,
    ScriptedParams,
    centre_at,
    min_jerk,
)

DT = 0.01


def run(params: ScriptedParams, force_model=None, *, extra: float = 0.3,
        feedback_until: float | None = None):
    """Step the operator on simulated time; returns (samples, forces [N perceived])."""
    op = ScriptedOperator(params, threaded=False)
    samples, forces = [], []
    n = int(round((params.total_duration + extra) / DT))
    for k in range(n + 1):
        t = 100.0 + k * DT
        s = op.step(t)
        samples.append(s)
        f = 0.0
        if force_model is not None:
            f = force_model(op.aperture)
            if feedback_until is None or t - 100.0 < feedback_until:
                op.feedback(np.full(params.n_fingers, f * params.feedback_scale), t)
        forces.append(f)
    return op, samples, np.array(forces)


def test_phases_in_order_and_timing():
    p = ScriptedParams(tremor_rms_m=0.0)
    op, samples, _ = run(p)
    seq = [samples[0].phase]
    for s in samples[1:]:
        if s.phase != seq[-1]:
            seq.append(s.phase)
    assert seq == [*PHASES, DONE]
    assert op.done and op.phase == DONE
    assert [s.seq for s in samples] == list(range(len(samples)))
    # sample times are on the 100 Hz grid from the first step
    assert np.allclose(np.diff([s.t for s in samples]), DT)
    first_lift = next(s.t for s in samples if s.phase == "lift") - 100.0
    assert first_lift == pytest.approx(p.durations.approach + p.durations.close, abs=DT)


def test_motion_is_smooth_and_follows_the_path():
    p = ScriptedParams(tremor_rms_m=0.0)
    op, samples, _ = run(p)
    tips = np.array([s.fingertips for s in samples])  # (K, 2, 3)
    centre = tips.mean(axis=1)  # (K, 3)
    v = np.diff(centre, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    assert np.max(np.linalg.norm(a, axis=1)) < 0.5  # [m/s^2]: no jumps anywhere
    assert np.max(np.abs(np.diff(a, axis=0))) / DT < 5.0  # [m/s^3] bounded jerk
    # at rest at every phase boundary (minimum-jerk segments)
    d = p.durations.as_tuple()
    for tb in np.cumsum(d):
        k = int(round(tb / DT))
        assert np.linalg.norm(v[min(k, len(v) - 1)]) < 5e-3
    np.testing.assert_allclose(centre[0], p.start_position, atol=1e-9)
    np.testing.assert_allclose(centre[-1], p.place_position, atol=1e-9)
    k_lift_top = int(round(sum(d[:3]) / DT))
    np.testing.assert_allclose(centre[k_lift_top],
                               np.add(p.pick_position, (0, 0, p.lift_height)), atol=1e-6)
    ts, path = op.planned_object_path()
    np.testing.assert_allclose(path[0], p.pick_position)
    np.testing.assert_allclose(path[-1], p.place_position)
    np.testing.assert_allclose(op.planned_displacement,
                               np.subtract(p.place_position, p.pick_position))
    # the hand frame rides with the centre
    np.testing.assert_allclose(samples[-1].hand_pose.position, p.place_position, atol=1e-9)


def test_min_jerk_profile():
    s = np.linspace(0, 1, 101)
    y = min_jerk(s)
    assert y[0] == 0 and y[-1] == 1 and np.all(np.diff(y) >= 0)
    assert float(min_jerk(0.5)) == pytest.approx(0.5)


def test_tremor_amplitude_band_and_seed():
    p = ScriptedParams(tremor_rms_m=0.3e-3, seed=3)
    _, with_t, _ = run(p)
    _, without, _ = run(replace(p, tremor_rms_m=0.0))
    tremor = np.array([a.fingertips - b.fingertips for a, b in zip(with_t, without,
                                                                     strict=True)])
    rms = np.sqrt(np.mean(tremor**2, axis=0))  # (M, 3)
    assert np.all((rms > 0.2e-3) & (rms < 0.5e-3)), rms
    spec = np.abs(np.fft.rfft(tremor[:, 0, 0])) ** 2
    f = np.fft.rfftfreq(tremor.shape[0], DT)
    band = (f >= 7.5) & (f <= 12.5)
    assert spec[band].sum() / spec.sum() > 0.9
    _, again, _ = run(p)
    assert np.array_equal(again[500].fingertips, with_t[500].fingertips)
    _, other, _ = run(replace(p, seed=4))
    assert not np.allclose(other[500].fingertips, with_t[500].fingertips)


@pytest.mark.parametrize("k", [500.0, 3000.0])
def test_squeeze_converges_to_the_target_force(k):
    """A simulated object: force = k * max(0, r0 - aperture) (perceived, robot side)."""
    p = ScriptedParams(tremor_rms_m=0.0)
    r0 = 0.08
    op, samples, forces = run(p, lambda a: k * max(0.0, r0 - a))
    phases = np.array([s.phase for s in samples])
    hold = np.isin(phases, ["lift", "carry", "place"])
    assert abs(forces[hold].mean() - 12.0) < 0.3
    assert np.all(np.abs(forces[hold] - 12.0) < 1.0)
    assert forces[hold].std() < 0.3
    assert forces[phases == "close"].max() < 12.0 * 1.3  # no big overshoot
    assert forces[phases == DONE][-1] == 0.0  # opened again
    assert op.perceived_force is not None


def test_the_lift_waits_for_the_squeeze_to_settle():
    """A slow regulator (half the pick-and-place gains) has not settled at 12 N when the
    planned close ends: the lift waits until the felt force has been within settle_tol_n of
    the target for settle_hold_s, and every later phase moves by that wait."""
    p = ScriptedParams(tremor_rms_m=0.0, kp=0.0005, ki=0.002, max_aperture_rate=0.01)
    op, samples, forces = run(p, lambda a: 3000.0 * max(0.0, 0.08 - a), extra=6.0)
    phases = np.array([s.phase for s in samples])
    t = np.array([s.t for s in samples]) - 100.0
    lift0 = int(np.flatnonzero(phases == "lift")[0])
    planned = p.durations.approach + p.durations.close
    assert op.settle_wait_s > 0.2
    assert t[lift0] == pytest.approx(planned + op.settle_wait_s, abs=2 * DT)
    hold = int(round(p.settle_hold_s / DT))  # the force fed back before each step
    assert np.all(np.abs(forces[lift0 - hold - 1:lift0 - 1] - p.target_force_n)
                  <= p.settle_tol_n)
    assert abs(forces[lift0 - hold - 2] - p.target_force_n) > p.settle_tol_n
    assert phases[-1] == DONE
    # a squeeze that never settles (the object gives at most 8 N) waits settle_max_s, no more
    op2, samples2, _ = run(p, lambda a: min(8.0, 3000.0 * max(0.0, 0.08 - a)), extra=6.0)
    assert op2.settle_wait_s == pytest.approx(p.settle_max_s, abs=DT)
    # open loop: nothing to wait for
    op3, _, _ = run(p)
    assert op3.settle_wait_s == 0.0


def test_open_loop_closes_by_the_nominal_amount_and_reopens():
    p = ScriptedParams(tremor_rms_m=0.0)
    op, samples, _ = run(p)
    spread = np.array([np.linalg.norm(s.fingertips[1] - s.fingertips[0]) for s in samples])
    phases = np.array([s.phase for s in samples])
    assert spread[0] == pytest.approx(p.aperture_open)
    held = spread[np.isin(phases, ["lift", "carry", "place"])]
    np.testing.assert_allclose(held, p.aperture_grasp, atol=1e-9)
    assert spread[-1] == pytest.approx(p.aperture_open)


def test_lost_feedback_holds_the_grip():
    p = ScriptedParams(tremor_rms_m=0.0)
    lost_at = p.durations.approach + p.durations.close + 0.5
    op, samples, _ = run(p, lambda a: 1000.0 * max(0.0, 0.08 - a), feedback_until=lost_at)
    phases = np.array([s.phase for s in samples])
    spread = np.array([np.linalg.norm(s.fingertips[1] - s.fingertips[0]) for s in samples])
    t = np.array([s.t - 100.0 for s in samples])
    after = (t > lost_at + p.feedback_timeout_s + 0.05) & np.isin(phases, ["carry", "place"])
    assert after.sum() > 100
    assert np.ptp(spread[after]) < 1e-6  # held where it was
    assert spread[after][0] < p.aperture_grasp + 0.01


def test_more_fingers_sit_on_the_virtual_sphere():
    p = ScriptedParams(n_fingers=3, tremor_rms_m=0.0)
    _, samples, _ = run(p, extra=0.0)
    s = samples[0]
    assert s.fingertip_names == ("thumb", "index", "middle")
    c = centre_at(0.0, p)
    np.testing.assert_allclose(np.linalg.norm(s.fingertips - c, axis=1), p.aperture_open / 2)


@pytest.mark.parametrize("kw", [{"n_fingers": 1}, {"aperture_grasp": 0.2}, {"rate_hz": 0},
                                {"feedback_scale": 0.0}, {"finger_names": ("a",)}])
def test_bad_params_name_the_field(kw):
    with pytest.raises(OperatorConfigError):
        ScriptedParams(**kw)


def test_threaded_mode_runs_at_its_rate_and_closes():
    op = ScriptedOperator(ScriptedParams())
    with op:
        time.sleep(0.5)
        s = op.latest()
        assert s is not None and not is_stale(s, time.monotonic(), 0.5)
        n = op.stats.samples
    # the grid index follows the clock (100 Hz for 0.5 s) even if the thread ran late
    assert 30 <= s.seq <= 80, s.seq
    assert n >= 5
    op.close()  # idempotent
    n_closed = op.stats.samples
    time.sleep(0.05)
    assert op.stats.samples == n_closed  # stopped


def test_a_hold_keeps_the_lifted_object_still_that_much_longer():
    p = ScriptedParams(tremor_rms_m=0.0, hold_s=5.0)
    base = ScriptedParams(tremor_rms_m=0.0)
    assert p.total_duration == pytest.approx(base.total_duration + 5.0)
    op, samples, _ = run(p)
    t = np.array([s.t for s in samples]) - 100.0
    phases = np.array([s.phase for s in samples])
    centre = np.array([s.fingertips for s in samples]).mean(axis=1)
    lift = np.flatnonzero(phases == "lift")
    d = p.durations
    # the phase stays "lift" for the motion and the hold; then carry, place and open as usual
    assert t[lift[-1]] - t[lift[0]] == pytest.approx(d.lift + 5.0, abs=2 * DT)
    top = np.asarray(p.pick_position) + [0.0, 0.0, p.lift_height]
    held = (t >= d.approach + d.close + d.lift) & (phases == "lift")
    assert held.sum() > 490 and np.allclose(centre[held], top, atol=1e-9)
    assert op.done and [ph for ph in PHASES if ph not in phases] == []
    with pytest.raises(OperatorConfigError):
        ScriptedParams(hold_s=-1.0)
