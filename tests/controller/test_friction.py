"""host.controller.friction and its use in TeamController (τ gains exactly τ_f)."""

from __future__ import annotations

import numpy as np
import pytest

from host.controller.friction import FrictionCompensation, FrictionState
from host.controller.team_controller import Gains, TeamController


def test_torque_is_smooth_coulomb_plus_viscous() -> None:
    fc = FrictionCompensation(coulomb=0.004, viscous=0.04, smoothing=0.002)
    dq = np.array([[-1.0, -0.002, 0.0, 0.002, 1.0, 0.1, -0.1]])
    tau = fc.torque(dq)
    np.testing.assert_allclose(tau[0, [0, 4]], [-0.004 - 0.04, 0.004 + 0.04])
    assert tau[0, 2] == 0.0
    assert 0 < tau[0, 3] < 0.004 and tau[0, 3] == -tau[0, 1]
    assert not FrictionCompensation().active
    with pytest.raises(ValueError):
        FrictionCompensation(coulomb=-1.0)


def test_team_controller_adds_the_compensation(point_team) -> None:
    """At rest the reference leads nothing and the measured q̇ is gated off: only the viscous
    term; once the reference moves, the Coulomb term of q̇_ref + q̇ as well."""
    team = point_team(3, seed=1)
    team.dqj = np.random.default_rng(2).normal(scale=0.01, size=team.dqj.shape)  # moving
    obs = team.observe()
    assert np.all(obs.dq != 0)
    fc = FrictionCompensation(coulomb=0.01, viscous=0.02)
    plain, comp = TeamController(3, Gains()), TeamController(3, Gains(), fc)
    ref = plain.latch(obs)
    comp.latch(obs)
    np.testing.assert_allclose(comp.step(obs, ref).tau - plain.step(obs, ref).tau,
                               0.02 * obs.dq, atol=1e-12)
    assert TeamController(3, Gains(), FrictionCompensation()).friction is None


def test_the_measured_part_follows_the_references_motion(point_team) -> None:
    team = point_team(3, seed=1)
    team.dqj = np.random.default_rng(2).normal(scale=0.01, size=team.dqj.shape)
    fc = FrictionCompensation(coulomb=0.01, viscous=0.0, smoothing=1.0, rest_release_s=0.1)
    plain, comp = TeamController(3, Gains()), TeamController(3, Gains(), fc)
    obs = team.observe()
    ref = plain.latch(obs)
    comp.latch(obs)
    ref.v_c_d = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1e-9])  # moving, q̇_ref ≈ 0
    d = comp.step(obs, ref).tau - plain.step(obs, ref).tau
    np.testing.assert_allclose(d, 0.01 * np.tanh(obs.dq), atol=1e-9)  # gate 1: q̇ leads
    ref.v_c_d = np.zeros(6)  # stopped: the gate fades over rest_release_s
    gates = []
    for k in range(1, 4):
        team.t = obs.t + 0.05 * k
        o = team.observe()
        plain.step(o, ref)
        comp.step(o, ref)
        gates.append(comp.friction_state.gate)
    np.testing.assert_allclose(gates, [0.5, 0.0, 0.0], atol=1e-9)


def test_online_identification_learns_from_the_feedback() -> None:
    """ḟ̂_c = γ clip(q̇_ref / q̇_a, ±1) τ_fb, bounded by adapt_range × coulomb."""
    fc = FrictionCompensation(coulomb=0.01, adapt_rate=2.0, adapt_range=(0.8, 1.5),
                              adapt_speed=0.05)
    f0 = np.full((1, 7), 0.01)
    dq_ref = np.array([[0.1, -0.1, 0.025, 0.0, 0.1, -0.1, 0.1]])
    tau_fb = np.array([[0.001, -0.001, 0.001, 0.001, -0.001, 0.001, 0.0]])
    f1 = fc.adapt(f0, tau_fb, dq_ref, 0.1)
    expect = 0.01 + 2.0 * 0.1 * np.array([1.0, 1.0, 0.5, 0.0, -1.0, -1.0, 0.0]) * 1e-3
    np.testing.assert_allclose(f1, expect[None], atol=1e-15)
    # the rate is the finite difference of the update
    np.testing.assert_allclose((fc.adapt(f0, tau_fb, dq_ref, 1e-6) - f0) / 1e-6,
                               (f1 - f0) / 0.1, rtol=1e-9, atol=1e-12)
    big = fc.adapt(f0, 100 * tau_fb, dq_ref, 1.0)  # bounded
    assert np.all(big <= 0.015 + 1e-15) and np.all(big >= 0.008 - 1e-15)
    np.testing.assert_array_equal(fc.adapt(f0, np.zeros_like(tau_fb), dq_ref, 0.1), f0)
    np.testing.assert_array_equal(FrictionCompensation(coulomb=0.01).adapt(
        f0, tau_fb, dq_ref, 0.1), f0)  # off by default
    with pytest.raises(ValueError):
        FrictionCompensation(coulomb=0.01, adapt_range=(1.2, 1.5))


def _joint_run(rate: float) -> tuple[float, float]:
    """One joint following q̇_ref = 0.3 sin(2π t / 4) rad/s under a PD, its true Coulomb
    friction 1.25 × the model's: (f̂_c at the end, the RMS tracking error of the last period)."""
    fc = FrictionCompensation(coulomb=0.8, adapt_rate=rate, adapt_range=(0.8, 1.5),
                              smoothing=1e-3)
    true_c, inertia, kp, kd, dt = 1.0, 0.5, 400.0, 40.0, 1e-3
    state = FrictionState(fc, 1, 1)
    q = dq = q_ref = 0.0
    err = []
    for k in range(20000):
        dq_ref = 0.3 * np.sin(2 * np.pi * k * dt / 4.0)
        q_ref += dq_ref * dt
        tau_fb = kp * (q_ref - q) + kd * (dq_ref - dq)
        tau_f = state.torque(np.array([[dq]]), np.array([[dq_ref]]), True, dt,
                             np.array([[tau_fb]]))[0, 0]
        dq += (tau_fb + tau_f - true_c * np.tanh(dq / 1e-3)) / inertia * dt
        q += dq * dt
        err.append(q_ref - q)
    return float(state.coulomb[0, 0]), float(np.sqrt(np.mean(np.square(err[-4000:]))))


def test_identification_learns_an_unknown_coulomb_friction() -> None:
    """The identification moves f̂_c from the model's 0.8 towards the true 1.0 and the
    tracking error falls; it stays below the true value (the feedback of the reversals, when
    the reference leads the joint, biases it low) and never leaves its range."""
    f_off, e_off = _joint_run(0.0)
    f_on, e_on = _joint_run(2.0)
    assert f_off == 0.8
    assert 0.84 < f_on < 1.0, f_on
    assert e_on < 0.95 * e_off, (e_on, e_off)  # measured 0.89
