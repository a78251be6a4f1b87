"""TeamController and ReferenceIntegrator: API, equivalence with the modular equations, and the
closed loop on a simple simulated team (conftest.PointTeam: redundant double integrators and a
rigid object held by stiff 6-DoF springs; no MuJoCo)."""

import math

import numpy as np
import pytest

from host.controller import dynamics as dyn
from host.controller import impedance as imp
from host.controller import quaternion as quat
from host.controller import subtasks as st
from host.controller.errors import ControllerError, GainError, NotLatchedError
from host.controller.team_controller import (
    Gains,
    ReferenceIntegrator,
    SubtaskReference,
    TeamController,
)
from host.team.interface import RobotTeam


def run(team, ctl, integ, seconds, command=None, record=None):
    """Close the loop for ``seconds``; command(t) -> (v_c_d, dv_c_d, v_r_d) or None."""
    out = None
    for k in range(int(round(seconds / team.dt))):
        t = k * team.dt
        if command is not None:
            vc, dvc, vr = command(t)
            ref = integ.step(team.dt, vc, vr, dvc)
        else:
            ref = integ.step(team.dt)
        out = ctl.step(team.observe(), ref)
        team.apply(out.tau)
        team.step()
        if record is not None:
            record(k, t, out, ref)
    return out


def test_gains_defaults_and_validation():
    g = Gains()
    assert g.D_c == (200.0, 200.0, 200.0, 5.0, 5.0, 5.0) and g.k_c == 500.0
    assert g.kappa_c == 15.0 and g.D_r == (300.0, 300.0, 300.0, 5.0, 5.0, 5.0)
    assert g.k_r == 500.0
    with pytest.raises(GainError, match="k_c"):
        Gains(k_c=-1.0)
    with pytest.raises(GainError, match="D_c"):
        Gains(D_c=(1.0, 2.0))
    with pytest.raises(GainError, match="centroid_weights"):
        Gains(centroid_weights="mass")
    with pytest.raises(GainError, match="kappa_r"):
        Gains(kappa_r=float("nan"))
    with pytest.raises(GainError):
        TeamController(1)


def test_point_team_is_a_robot_team(point_team):
    assert isinstance(point_team(2), RobotTeam)


def test_step_before_latch_raises(point_team):
    team = point_team(2)
    ctl = TeamController(2)
    with pytest.raises(NotLatchedError):
        ctl.step(team.observe(), None)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_step_equals_the_modular_equations(point_team, n):
    """The fused step computes exactly (2), (10)–(16), (20)–(25) as the pure functions do."""
    team = point_team(n, seed=n)
    ctl = TeamController(n, Gains(jdot_compensation=False, subtask_coriolis=True))
    obs = team.observe()
    ref = ctl.latch(obs)
    rng = np.random.default_rng(n)
    # a reference away from the state, a moving team, measured wrenches
    ref.p_c_d = ref.p_c_d + rng.normal(scale=0.01, size=3)
    ref.q_c_d = quat.mul(quat.from_rotvec(rng.normal(scale=0.05, size=3)), ref.q_c_d)
    ref.v_c_d = rng.normal(scale=0.05, size=6)
    ref.dv_c_d = rng.normal(scale=0.1, size=6)
    ref.p_r_d = rng.normal(scale=0.005, size=(n - 1, 3))
    ref.q_r_d = quat.mul(quat.from_rotvec(rng.normal(scale=0.02, size=(n - 1, 3))), ref.q_r_d)
    ref.v_r_d = rng.normal(scale=0.02, size=(n - 1, 6))
    obs.dq = rng.normal(scale=0.1, size=obs.dq.shape)
    obs.v = np.einsum("nij,nj->ni", obs.J, obs.dq)
    obs.p = obs.p + rng.normal(scale=0.003, size=obs.p.shape)
    obs.quat = quat.mul(quat.from_rotvec(rng.normal(scale=0.02, size=(n, 3))), obs.quat)
    obs.h_m = rng.normal(size=(n, 6))
    out = ctl.step(obs, ref)

    g = ctl.gains
    grasp = ctl.grasp
    td = dyn.task_dynamics(obs.J, obs.Mq, g.inertia_damping)
    r = st.offsets_world(obs.quat, grasp)
    W = st.grasp_map(r)
    r_pair = st.pair_offsets(r)
    Mc = st.cooperative_inertia(td.Lam, W)
    Jc = st.blocks_to_dense(st.J_c_consistent_blocks(td.Lam, W))
    v_c = Jc @ obs.v.reshape(-1)
    v_r = st.apply_J_r(obs.v, r_pair)
    p_c, q_c = st.f_c(obs.p, obs.quat, grasp)
    p_r, q_r = st.f_r(obs.p, obs.quat, grasp)
    hK_c = imp.cooperative_stiffness(p_c - ref.p_c_d, imp.orientation_error(q_c, ref.q_c_d),
                                     g.k_c, g.kappa_c)
    hc_cmd = imp.cooperative_impedance(Mc, ref.dv_c_d, v_c - ref.v_c_d, np.array(g.D_c), hK_c)
    hK_r = imp.relative_stiffness(p_r - ref.p_r_d, imp.orientation_error(q_r, ref.q_r_d),
                                  quat.to_matrix(obs.quat[1:]), g.k_r, g.kappa_r)
    hr_cmd = imp.relative_compliance(v_r - ref.v_r_d, np.array(g.D_r), hK_r)
    # subtask velocity terms (Gains.subtask_coriolis), written densely
    w = v_c[3:]
    rdot = np.cross(obs.v[:, 3:], r)  # ṙ_i = ω_i × r_i
    acc = np.zeros((n, 6))
    acc[:, :3] = np.cross(w, rdot)  # Ẇ_i v_c
    cg = dyn.task_space_bias(td, obs.bias) + np.einsum("nij,nj->ni", td.Lam, acc)
    M = st.block_diag(td.Lam)
    x = (obs.v.reshape(-1) - st.grasp_map_dense(r) @ v_c)  # J_r^#M v_r
    Wdot = np.zeros((n, 6, 6))
    Wdot[:, :3, 3:] = -quat.skew(rdot)
    c_coop = -Wdot.reshape(-1, 6).T @ (M @ x)  # −Ẇᵀ M x
    Jr = st.J_r_dense(r_pair)
    Jrdot = np.zeros_like(Jr)
    for k in range(n - 1):
        Jrdot[6 * k:6 * k + 3, 6 * k + 3:6 * k + 6] = quat.skew(rdot[k] - rdot[k + 1])
    Jr_pinv = st.weighted_pinv(Jr, M)
    c_rel_team = -M @ Jr_pinv @ (Jrdot @ x)  # −M J_r^#M J̇_r x
    h = (cg + (Jc.T @ (hc_cmd + c_coop)).reshape(n, 6) + st.apply_J_rT(hr_cmd, r_pair)
         + c_rel_team.reshape(n, 6))
    tau = dyn.joint_torques(obs.J, td, h, obs.bias,
                            imp.posture_torque(obs.q, obs.dq, ctl.q_ns, g.k_ns, g.d_ns))
    c_rel = Jr_pinv.T @ c_rel_team  # = −M_r J̇_r x

    assert np.allclose(out.p_c, p_c, atol=1e-12) and np.allclose(out.v_c, v_c, atol=1e-10)
    assert np.allclose(out.p_r, p_r, atol=1e-12) and np.allclose(out.v_r, v_r, atol=1e-12)
    assert np.allclose(np.abs(np.sum(out.q_c * q_c)), 1.0)
    assert np.allclose(out.M_c, Mc, atol=1e-9)
    assert np.allclose(out.h, h, atol=1e-8)
    assert np.allclose(out.tau, tau, atol=1e-8)
    # (12), (16) and the laws as the paper writes them (with restoring signs):
    # h_c = c_c + g_c + M_c v̇_c^d − D_c(v_c − v_c^d) − h_c^K, h_r = c_r + g_r − D_r(…) − h_r^K
    assert np.allclose(out.h_c, st.cooperative_wrench(cg, W) + hc_cmd + c_coop, atol=1e-8)
    Minv = np.linalg.inv(td.Lam)
    assert np.allclose(out.h_r, st.relative_wrench(cg, Minv, r_pair) + hr_cmd
                       + c_rel.reshape(n - 1, 6), atol=1e-7)
    assert np.allclose(out.h_r, st.relative_wrench(out.h, Minv, r_pair), atol=1e-7)
    assert np.allclose(out.h_c_m, st.cooperative_wrench(obs.h_m, W), atol=1e-10)
    assert np.allclose(out.h_r_m, st.relative_wrench(obs.h_m, Minv, r_pair), atol=1e-8)
    # power duality on the controller's own outputs
    assert np.isclose(np.sum(out.h * obs.v), out.h_c @ out.v_c + np.sum(out.h_r * out.v_r))


def test_step_rejects_non_finite(point_team):
    team = point_team(2)
    ctl = TeamController(2)
    obs = team.observe()
    ref = ctl.latch(obs)
    obs.bias[0, 0] = np.nan
    with pytest.raises(ControllerError, match="not finite"):
        ctl.step(obs, ref)


def test_latch_holds_still(point_team):
    """Latched on a resting team, the hold reference produces no motion (gravity compensated)."""
    team = point_team(3, seed=5)
    ctl = TeamController(3)
    ref = ctl.latch(team.observe())
    integ = ctl.integrator(ref)
    out = run(team, ctl, integ, 0.5)
    assert np.max(np.abs(out.e_c)) < 1e-6 and np.max(np.abs(out.e_r)) < 1e-6


@pytest.mark.parametrize("n", [2, 4])
def test_settles_on_set_points_with_object(point_team, n):
    team = point_team(n, seed=10 + n, gravity=True)
    ctl = TeamController(n)
    ref = ctl.latch(team.observe())
    ref.p_c_d = ref.p_c_d + np.array([0.02, -0.01, 0.015])
    ref.q_c_d = quat.mul(quat.from_rotvec(np.array([0.0, 0.05, 0.1])), ref.q_c_d)
    integ = ctl.integrator(ref)
    out = run(team, ctl, integ, 3.0)
    assert np.max(np.abs(out.e_c[:3])) < 2e-4  # [m]
    assert np.max(np.abs(out.e_c[3:])) < 2e-3  # [rad]
    assert np.max(np.abs(out.e_r)) < 2e-4
    assert np.max(np.abs(out.v_c)) < 1e-3
    # the object followed the team
    assert np.linalg.norm(team.obj.p - out.p_c) < 0.05


def test_impedance_energy_decreases(point_team):
    """No gravity, constant set points: team + object + controller-spring energy decreases.
    (The paper's law: the integral action of host.controller.integral stores energy of its
    own and is tested in test_integral.py.)"""
    n = 3
    team = point_team(n, seed=4, gravity=False)
    ctl = TeamController(n, Gains(k_ns=0.0, d_ns=0.0, integral_k_i=(0.0,) * 6))
    ref = ctl.latch(team.observe())
    ref.p_c_d = ref.p_c_d + np.array([0.03, 0.02, -0.02])
    ref.q_c_d = quat.mul(quat.from_rotvec(np.array([0.1, -0.05, 0.15])), ref.q_c_d)
    integ = ctl.integrator(ref)
    energies = []

    def record(k, t, out, r):
        e = out.energy
        energies.append(e.potential_c + e.potential_r + team.kinetic()
                        + team.obj.energy(team.p, team.quat))

    run(team, ctl, integ, 2.5, record=record)
    E = np.array(energies)
    assert E[-1] < 1e-4 * E[0]
    # non-increasing up to the sampled-data (1 kHz zero-order hold) ripple …
    assert np.max(np.diff(E)) <= 3e-4 * E[0]
    # … and strictly decreasing over every 20 ms until it is negligible
    S = E[::20]
    live = S[:-1] > 1e-6 * E[0]
    assert np.all(S[1:][live] < S[:-1][live])


def paper_profile(t):
    """Experiment (i)-like cooperative command, plus the rotation of (ii)."""
    a = np.array([0.0, 0.07, 0.07, 0.0, 0.0, -0.07])
    w = 2 * np.pi * np.array([0.0, 1 / 16, 1 / 8, 0.0, 0.0, 1 / 6]) * 4
    return a * np.sin(w * t), a * w * np.cos(w * t), None


@pytest.mark.parametrize("n", [2, 3, 4])
def test_cooperative_motion_leaves_relative_subtask_undisturbed(point_team, n):
    team = point_team(n, seed=20 + n, with_object=False)
    ctl = TeamController(n)
    integ = ctl.integrator(ctl.latch(team.observe()))
    peak = {"vc": 0.0, "vr": 0.0, "er": 0.0, "ec": 0.0}

    def record(k, t, out, ref):
        peak["vc"] = max(peak["vc"], np.max(np.abs(out.v_c)))
        peak["ec"] = max(peak["ec"], np.max(np.abs(out.v_c - ref.v_c_d)))
        peak["vr"] = max(peak["vr"], np.max(np.abs(out.v_r)))
        peak["er"] = max(peak["er"], np.max(np.abs(out.e_r)))

    run(team, ctl, integ, 2.0, command=paper_profile, record=record)
    assert peak["vc"] > 0.05
    assert peak["ec"] < 5e-3 * peak["vc"]  # tracking
    assert peak["vr"] < 1e-4 * peak["vc"]  # decoupled: no relative motion
    assert peak["er"] < 1e-5  # [m, rad]


@pytest.mark.parametrize("n", [2, 3, 4])
def test_relative_motion_leaves_cooperative_subtask_undisturbed(point_team, n):
    team = point_team(n, seed=30 + n, with_object=False)
    ctl = TeamController(n)
    integ = ctl.integrator(ctl.latch(team.observe()))
    obs = team.observe()
    c = obs.p.mean(axis=0)
    nh = (obs.p - c) / np.linalg.norm(obs.p - c, axis=1, keepdims=True)
    jn = np.zeros((n - 1, 6))
    jn[:, :3] = nh[:-1] - nh[1:]  # J_r n̂: open along the normals, then close

    def command(t):
        return np.zeros(6), np.zeros(6), 0.05 * math.sin(2 * math.pi * t) * jn

    peak = {"vc": 0.0, "vr": 0.0, "ec": 0.0}

    def record(k, t, out, ref):
        peak["vc"] = max(peak["vc"], np.max(np.abs(out.v_c)))
        peak["vr"] = max(peak["vr"], np.max(np.abs(out.v_r)))
        peak["ec"] = max(peak["ec"], np.max(np.abs(out.e_c)))

    run(team, ctl, integ, 1.0, command=command, record=record)
    assert peak["vr"] > 0.05
    # The dynamics are decoupled exactly (the coupling (15) is zero); what remains is the
    # non-integrability of v_c = J_c v against the coordinates x_c = f_c(x) of (10): the EEs
    # rotate a little while they realise a relative motion (the r_k,k+1 × ω_k lever of (14)),
    # which turns the averaged q_c of (10) but not J_c v: a few % (docs/controller.md §5).
    assert peak["vc"] < 3e-2 * peak["vr"]
    assert peak["ec"] < 1e-3  # [m, rad]


def test_integrator_integrates_and_freezes():
    ref = SubtaskReference(p_c_d=np.zeros(3), q_c_d=quat.IDENTITY.copy(), v_c_d=np.zeros(6),
                           dv_c_d=np.zeros(6), p_r_d=np.zeros((1, 3)),
                           q_r_d=np.array([[1.0, 0, 0, 0]]), v_r_d=np.zeros((1, 6)))
    integ = ReferenceIntegrator(ref)
    v = np.array([0.1, 0, 0, 0, 0, 0.5])
    for _ in range(1000):
        integ.step(1e-3, v_c_d=v, v_r_d=np.array([[0.0, 0.02, 0, 0, 0, 0]]))
    r = integ.reference
    assert np.allclose(r.p_c_d, [0.1, 0, 0], atol=1e-9)
    assert np.allclose(quat.to_rotvec(r.q_c_d), [0, 0, 0.5], atol=1e-9)
    assert r.p_r_d[0, 1] > 0.019  # carried with the rotation, mostly along y
    snap = r.copy()
    integ.freeze()
    assert integ.frozen
    for _ in range(100):
        integ.step(1e-3, v_c_d=v)
    r = integ.reference
    assert np.allclose(r.p_c_d, snap.p_c_d) and np.allclose(r.q_c_d, snap.q_c_d)
    assert np.allclose(r.p_r_d, snap.p_r_d)
    assert np.all(r.v_c_d == 0) and np.all(r.v_r_d == 0)
    integ.resume()
    integ.step(1e-3)
    assert np.allclose(integ.reference.v_c_d, v)
    with pytest.raises(GainError):
        integ.step(0.0)
    with pytest.raises(GainError):
        integ.command(v_c_d=np.array([np.nan] * 6))
    assert r.x_c_d.shape == (7,) and r.x_r_d.shape == (1, 7)


def test_frozen_reference_keeps_the_grasp(point_team):
    """Stale operator input: the team stops and keeps squeezing (docs/device.md,
    docs/session.md)."""
    team = point_team(2, seed=3, gravity=True)
    ctl = TeamController(2)
    integ = ctl.integrator(ctl.latch(team.observe()))
    squeeze = np.array([[-0.02, 0, 0, 0, 0, 0]])
    run(team, ctl, integ, 0.5, command=lambda t: (np.array([0, 0, 0.05, 0, 0, 0]), None,
                                                   squeeze if t < 0.2 else np.zeros((1, 6))))
    integ.freeze()
    out = run(team, ctl, integ, 1.0, command=lambda t: (np.array([0, 0, 0.05, 0, 0, 0]), None,
                                                         squeeze))
    assert np.max(np.abs(out.v_c)) < 1e-3
    assert abs(integ.reference.p_r_d[0, 0] + 0.004) < 1e-3  # the squeeze stays set
    assert np.linalg.norm(out.h_r_m[0, :3]) > 1.0  # the object is still squeezed


def test_sampled_data_margin_of_the_test_team(point_team):
    """The paper's gains at 1 kHz are well inside the zero-order-hold limit (2) here."""
    for n in (2, 4):
        team = point_team(n, seed=n)
        ctl = TeamController(n)
        obs = team.observe()
        ctl.latch(obs)
        m = ctl.sampled_data_margin(obs, team.dt)
        assert 0.0 < m["cooperative"] < 1.0 and 0.0 < m["relative"] < 1.0
