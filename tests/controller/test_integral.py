"""host.controller.integral and its place in the law: h_c gains exactly h_c^I = −K_I ∫ e_c,
bounded, inside its band, restarted with each grasp, and it removes the error of a constant
disturbance that the paper's impedance alone leaves at d / k_c."""

from __future__ import annotations

import numpy as np
import pytest

from host.controller.errors import GainError
from host.controller.integral import CooperativeIntegral
from host.controller.team_controller import Gains, TeamController

K_I = (1000.0, 1000.0, 1000.0, 10.0, 10.0, 10.0)
LIMIT = (5.0, 5.0, 5.0, 0.5, 0.5, 0.5)


def test_integrates_the_error_inside_its_band_and_clamps() -> None:
    ig = CooperativeIntegral(K_I, LIMIT, (0.005, 0.05))
    e = np.array([1e-3, -2e-3, 0.0, 0.01, 0.0, -0.02])
    ig.update(e, 0.01)
    np.testing.assert_allclose(ig.z, e * 0.01)
    np.testing.assert_allclose(ig.wrench, -np.asarray(K_I) * e * 0.01)
    # the finite difference of the wrench is −K_I e
    w0 = ig.wrench.copy()
    ig.update(e, 1e-6)
    np.testing.assert_allclose((ig.wrench - w0) / 1e-6, -np.asarray(K_I) * e, rtol=1e-6)
    for _ in range(10000):  # winds up to its bound, not beyond
        ig.update(e, 0.01)
    assert np.all(np.abs(ig.wrench) <= np.asarray(LIMIT) + 1e-12)
    np.testing.assert_allclose(np.abs(ig.wrench)[[0, 1, 3, 5]], np.asarray(LIMIT)[[0, 1, 3, 5]])
    z = ig.z.copy()
    ig.update(np.array([0.01, 0, 0, 0, 0, 0]), 0.01)  # 1 cm: outside the 5 mm band
    np.testing.assert_array_equal(ig.z, z)
    ig.update(np.array([0, 0, 0, 0.1, 0, 0]), 0.01)  # 0.1 rad: outside the 0.05 rad band
    np.testing.assert_array_equal(ig.z, z)
    ig.reset()
    assert not np.any(ig.wrench)
    assert not CooperativeIntegral((0.0,) * 6, LIMIT, (1, 1)).active


def test_the_law_gains_exactly_the_integral_wrench(point_team) -> None:
    """h_c = Wᵀh = c_c + g_c + h_c^cmd (12): with the integral, h_c^cmd gains −K_I z, the
    integral of the earlier periods' errors (the first step after a latch is the paper's)."""
    team = point_team(3, seed=2)
    obs = team.observe()
    plain = TeamController(3, Gains(integral_k_i=(0.0,) * 6))
    withi = TeamController(3, Gains(integral_k_i=K_I, integral_limit=LIMIT))
    assert plain.integral is None and withi.integral is not None
    ref = plain.latch(obs)
    withi.latch(obs)
    ref.p_c_d = ref.p_c_d + np.array([1e-3, -5e-4, 2e-4])  # a small, constant error
    a, b = plain.step(obs, ref), withi.step(obs, ref)
    np.testing.assert_allclose(b.tau, a.tau, atol=1e-12)  # z = 0 at the first step
    errors = []
    for k in range(1, 6):
        team.t = obs.t + 1e-3 * k
        o = team.observe()
        z = withi.integral.z.copy()
        a, b = plain.step(o, ref), withi.step(o, ref)
        np.testing.assert_allclose(b.h_c - a.h_c, -np.asarray(K_I) * z, atol=1e-9)
        errors.append(b.e_c)
    # z sums each period's error times its period (1 ms)
    np.testing.assert_allclose(withi.integral.z, 1e-3 * np.sum(errors, axis=0), rtol=1e-9,
                               atol=1e-15)
    withi.latch(o)  # a new grasp restarts it
    assert not np.any(withi.integral.z)


def _hold_against(point_team, integral: bool) -> np.ndarray:
    """The team holds its latched pose against a constant 2 N push on robot 0 along x (no
    object); returns the cooperative position error [m] after 4 s."""
    team = point_team(2, seed=3, with_object=False)
    gains = Gains() if integral else Gains(integral_k_i=(0.0,) * 6)
    ctl = TeamController(2, gains)
    obs = team.observe()
    integ = ctl.integrator(ctl.latch(obs))
    push = np.zeros((2, 6))
    push[0, 0] = 2.0
    out = None
    for _ in range(4000):
        team.h_m = push.copy()
        out = ctl.step(team.observe(), integ.step(team.dt))
        team.apply(out.tau)
        team.step()  # the team applies Jᵀ h_m, the push, itself
    assert out is not None
    return out.e_c[:3]


def test_a_constant_disturbance_leaves_no_error(point_team) -> None:
    e_pd = _hold_against(point_team, integral=False)
    e_pi = _hold_against(point_team, integral=True)
    assert e_pd[0] == pytest.approx(2.0 / 500.0, rel=0.05)  # d / k_c, the impedance's
    assert abs(e_pi[0]) < 0.02 * abs(e_pd[0]), (e_pi, e_pd)


def test_gains_are_validated() -> None:
    with pytest.raises(GainError, match="integral_k_i"):
        Gains(integral_k_i=(1.0, 2.0))
    with pytest.raises(GainError, match="integral_band"):
        Gains(integral_band=(0.01, -1.0))


def _ceiling(gains: Gains, lam_t: float, lam_r: float) -> np.ndarray:
    """ρ D_j k_j / λ_max per axis (6,), the ceiling TeamController.step hands to schedule for
    the largest eigenvalues λ_max of M_c's translational [kg] and rotational [kg m²] blocks."""
    dk = np.asarray(gains.D_c) * np.array([gains.k_c] * 3 + [gains.kappa_c] * 3)
    return gains.integral_routh_share * dk / np.repeat([lam_t, lam_r], 3)


def test_the_schedule_keeps_the_gain_within_the_routh_share_and_is_bumpless() -> None:
    g = Gains()
    nominal = np.asarray(g.integral_k_i)
    ig = CooperativeIntegral(g.integral_k_i, g.integral_limit, g.integral_band)
    e = np.array([1e-3, -2e-3, 5e-4, 0.01, -0.005, 0.02])
    for _ in range(50):  # a wrench well inside the clamp, so only the rescale can move it
        ig.update(e, 1e-3)
    assert np.all(np.abs(ig.wrench) < 0.5 * np.asarray(g.integral_limit))
    # (inertia [kg], [kg m²]): N = 8's held pose (both blocks below nominal), a light team
    # (nominal everywhere), N = 2's (translation only), then back up to the nominal
    for lam_t, lam_r in ((150.0, 4.3), (10.0, 1.0), (58.0, 1.0), (150.0, 4.3), (1.0, 0.1)):
        ceiling = _ceiling(g, lam_t, lam_r)
        w0 = ig.wrench.copy()
        ig.schedule(ceiling)
        np.testing.assert_allclose(ig.k_i, np.minimum(nominal, ceiling), rtol=1e-12)
        assert np.all(ig.k_i <= nominal)
        np.testing.assert_allclose(ig.wrench, w0, rtol=1e-12, atol=1e-15)  # no jump
        ig.update(e, 1e-3)  # and it integrates with the gain in use from then on
        np.testing.assert_allclose((ig.wrench - w0) / 1e-3, -ig.k_i * e, rtol=1e-9)
    # N = 8: 0.3 · 200 · 500 / 150 = 200 N/(m s), 0.3 · 5 · 15 / 4.3 ≈ 5.2 N m/(rad s)
    ig.schedule(_ceiling(g, 150.0, 4.3))
    np.testing.assert_allclose(ig.k_i, [200.0] * 3 + [22.5 / 4.3] * 3)
    # the bound follows the gain: a wound-up integrator stays within ±limit at the new gain
    for _ in range(100000):
        ig.update(e, 1e-3)
    np.testing.assert_allclose(np.abs(ig.wrench), g.integral_limit)
    ig.schedule(_ceiling(g, 58.0, 1.0))
    np.testing.assert_allclose(np.abs(ig.wrench), g.integral_limit)
    # a huge inertia or a zero ceiling never raises the gain or turns the sign
    ig.schedule(np.zeros(6))
    assert not np.any(ig.k_i) and not np.any(ig.wrench)
    ig.schedule(np.full(6, 1e9))
    np.testing.assert_allclose(ig.k_i, nominal)
