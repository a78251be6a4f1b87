"""host.controller.friction and its use in TeamController (τ gains exactly τ_f)."""

from __future__ import annotations

import numpy as np
import pytest

from host.controller.friction import FrictionCompensation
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
    team = point_team(3, seed=1)
    team.dqj = np.random.default_rng(2).normal(scale=0.01, size=team.dqj.shape)  # moving
    obs = team.observe()
    assert np.all(obs.dq != 0)
    fc = FrictionCompensation(coulomb=0.01, viscous=0.02)
    plain, comp = TeamController(3, Gains()), TeamController(3, Gains(), fc)
    ref = plain.latch(obs)
    comp.latch(obs)
    np.testing.assert_allclose(comp.step(obs, ref).tau - plain.step(obs, ref).tau,
                               fc.torque(obs.dq), atol=1e-12)
    assert TeamController(3, Gains(), FrictionCompensation()).friction is None


def test_reference_leads_the_coulomb_term_only() -> None:
    fc = FrictionCompensation(coulomb=0.01, viscous=0.05, smoothing=0.002)
    at_rest, ref = np.zeros((1, 7)), np.full((1, 7), 0.1)
    np.testing.assert_allclose(fc.torque(at_rest, ref), 0.01 * np.tanh(0.1 / 0.002))
    np.testing.assert_array_equal(fc.torque(at_rest), at_rest)  # measured q̇ alone: nothing
    off = FrictionCompensation(coulomb=0.01, viscous=0.05, reference=False)
    np.testing.assert_array_equal(off.torque(at_rest, ref), at_rest)


def test_team_controller_leads_with_the_references_joint_velocity(point_team) -> None:
    """At rest, with v_c^d ≠ 0, the added torque is the Coulomb term of q̇_ref, and q̇_ref
    makes the commanded rigid-grasp twist: J_i q̇_ref,i = W_i v_c^d."""
    team = point_team(3, seed=1)
    team.dqj = np.zeros_like(team.dqj)
    obs = team.observe()
    fc = FrictionCompensation(coulomb=0.01, viscous=0.02, smoothing=1.0)  # tanh ≈ linear
    plain, comp = TeamController(3, Gains()), TeamController(3, Gains(), fc)
    ref = plain.latch(obs)
    comp.latch(obs)
    ref.v_c_d = np.array([0.01, -0.02, 0.005, 0.0, 0.0, 0.03])
    d_tau = comp.step(obs, ref).tau - plain.step(obs, ref).tau
    dq_ref = np.arctanh(d_tau / 0.01)  # smoothing 1 rad/s
    r = comp.step(obs, ref).r  # grasp offsets r_i (world)
    for i in range(3):
        twist = obs.J[i] @ dq_ref[i]
        expect = np.concatenate([ref.v_c_d[:3] - np.cross(r[i], ref.v_c_d[3:]),
                                 ref.v_c_d[3:]])  # W_i v_c = [v − S(r_i) ω; ω] = [v + ω × r_i; ω]
        np.testing.assert_allclose(twist, expect, atol=1e-5)


def test_h_c_m_fast_path_equals_the_wrench_maps(point_team) -> None:
    team = point_team(4, seed=3)
    obs = team.observe()
    obs.h_m[:] = np.random.default_rng(4).normal(size=obs.h_m.shape)
    ctl = TeamController(4, Gains())
    out = ctl.step(obs, ctl.latch(obs))
    fast = out.h_c_m.copy()  # before the maps exist
    np.testing.assert_allclose(fast, out._wrench_maps()[0][1], atol=1e-12)
