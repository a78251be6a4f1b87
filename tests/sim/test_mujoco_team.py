"""MujocoTeam: Jacobians, inertia, measured wrench sign and frame, control-period refusal."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from host.team.interface import RobotTeam, TeamObservation
from sim.team.errors import StepError
from sim.team.mujoco_team import MujocoTeam, SensorNoise
from sim.team.scene import SceneConfig, build_scene


@pytest.fixture(scope="module")
def team3() -> MujocoTeam:
    return MujocoTeam(build_scene(SceneConfig(n_robots=3)), noise=SensorNoise.off())


def _random_state(team: MujocoTeam, rng: np.random.Generator) -> None:
    m, d = team.model, team.data
    team.reset()
    d.qpos[team._qadr] += rng.uniform(-0.3, 0.3, (team.n_robots, 7))
    d.qvel[team._dof] = rng.uniform(-0.5, 0.5, (team.n_robots, 7))
    mujoco.mj_forward(m, d)


def _quat_log_diff(q1: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of q1 * q0⁻¹ (world frame)."""
    q0i = np.zeros(4)
    mujoco.mju_negQuat(q0i, q0)
    dq = np.zeros(4)
    mujoco.mju_mulQuat(dq, q1, q0i)
    w = np.zeros(3)
    mujoco.mju_quat2Vel(w, dq, 1.0)
    return w


def test_is_a_robot_team(team3: MujocoTeam) -> None:
    assert isinstance(team3, RobotTeam)
    obs = team3.observe()
    assert isinstance(obs, TeamObservation)
    obs.validate()
    assert obs.J.shape == (3, 6, 7) and obs.Mq.shape == (3, 7, 7) and obs.h_m.shape == (3, 6)
    assert team3.dt == pytest.approx(1e-3)


def test_jacobian_matches_finite_differences(team3: MujocoTeam) -> None:
    rng = np.random.default_rng(1)
    for _ in range(3):
        _random_state(team3, rng)
        obs = team3.observe()
        eps = 1e-6
        for i in range(team3.n_robots):
            for k in range(7):
                d = team3.data
                q_save = d.qpos.copy()
                d.qpos[team3._qadr[i, k]] += eps
                mujoco.mj_forward(team3.model, d)
                o2 = team3.observe()
                d.qpos[:] = q_save
                mujoco.mj_forward(team3.model, d)
                dp = (o2.p[i] - obs.p[i]) / eps
                dw = _quat_log_diff(o2.quat[i], obs.quat[i]) / eps
                np.testing.assert_allclose(obs.J[i, :3, k], dp, atol=1e-5)
                np.testing.assert_allclose(obs.J[i, 3:, k], dw, atol=1e-5)
        # twists are J dq
        np.testing.assert_allclose(obs.v, np.einsum("nij,nj->ni", obs.J, obs.dq), atol=1e-12)


def test_twist_matches_motion_over_one_period(team3: MujocoTeam) -> None:
    rng = np.random.default_rng(2)
    team3.reset()  # home: pads clear of the object, no contact during the period
    team3.data.qvel[team3._dof] = rng.uniform(-0.2, 0.2, (3, 7))
    mujoco.mj_forward(team3.model, team3.data)
    o0 = team3.observe()
    team3.apply(o0.bias)
    team3.step()
    o1 = team3.observe()
    v_fd = (o1.p - o0.p) / team3.dt
    np.testing.assert_allclose(v_fd, 0.5 * (o0.v[:, :3] + o1.v[:, :3]), atol=2e-3)


def test_inertia_blocks_match_rne(team3: MujocoTeam) -> None:
    m, d = team3.model, team3.data
    _random_state(team3, np.random.default_rng(3))
    obs = team3.observe()
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    for i in range(3):
        for j in range(3):
            if i != j:  # the arms are dynamically independent: no cross terms
                assert np.all(full[np.ix_(team3._dof[i], team3._dof[j])] == 0.0)
    # M e_k = rne(qacc = e_k) − rne(qacc = 0), column by column
    r0 = np.zeros(m.nv)
    d.qacc[:] = 0.0
    mujoco.mj_rne(m, d, 1, r0)
    np.testing.assert_allclose(obs.bias.ravel(), r0[team3._dof.ravel()], atol=1e-9)
    for i in range(3):
        for k in range(7):
            d.qacc[:] = 0.0
            d.qacc[team3._dof[i, k]] = 1.0
            r = np.zeros(m.nv)
            mujoco.mj_rne(m, d, 1, r)
            col = (r - r0)[team3._dof[i]]
            col[k] += m.dof_armature[team3._dof[i, k]]  # rotor inertia: in M, not in rne
            np.testing.assert_allclose(obs.Mq[i][:, k], col, atol=1e-9)
        assert np.all(np.linalg.eigvalsh(obs.Mq[i]) > 0)


def test_measured_wrench_is_the_push_on_the_robot_in_world_frame_at_the_tip() -> None:
    team = MujocoTeam(build_scene(SceneConfig(n_robots=2)), noise=SensorNoise.off())
    d = team.data
    q0 = team.observe().q
    F = np.array([3.0, -5.0, 7.0])  # [N] world frame, applied by "the environment" on pad 0
    T = np.array([0.2, -0.1, 0.3])  # [N m]
    kp = np.array([400.0, 400, 200, 200, 100, 50, 50])
    for _ in range(2000):
        obs = team.observe()
        # joint PD around home + gravity compensation keeps the arm nearly still
        team.apply(obs.bias + kp * (q0 - obs.q) - 0.1 * kp * obs.dq)
        d.xfrc_applied[team._pad_body[0]] = np.concatenate([F, T])
        team.step()
    obs = team.observe()
    c = d.xipos[team._pad_body[0]]  # xfrc acts at the pad's centre of mass
    expected_t = T + np.cross(c - obs.p[0], F)  # torque about the pad tip p_0
    np.testing.assert_allclose(obs.h_m[0, :3], F, atol=0.02)
    np.testing.assert_allclose(obs.h_m[0, 3:], expected_t, atol=0.005)
    np.testing.assert_allclose(obs.h_m[1], 0.0, atol=0.02)  # the other arm feels nothing
    assert np.linalg.norm(obs.dq) < 1e-2


def test_noise_is_seeded_and_bias_is_constant() -> None:
    scene = build_scene(SceneConfig(n_robots=2))
    a = MujocoTeam(scene, seed=7)
    b = MujocoTeam(scene, seed=7)
    c = MujocoTeam(scene, seed=8)
    ha, hb, hc = a.observe().h_m, b.observe().h_m, c.observe().h_m
    np.testing.assert_array_equal(ha, hb)
    assert not np.allclose(ha, hc)
    a.reset()
    np.testing.assert_array_equal(a.observe().h_m, ha)  # reset re-seeds


def test_control_period_must_be_whole_number_of_physics_steps() -> None:
    scene = build_scene(SceneConfig(n_robots=2, timestep=0.0005))
    assert MujocoTeam(scene, control_dt=1e-3).n_substeps == 2
    with pytest.raises(StepError, match="control_dt"):
        MujocoTeam(scene, control_dt=0.00075)
    with pytest.raises(StepError, match="control_dt"):
        MujocoTeam(scene, control_dt=0.0002)


def test_torques_are_clipped_and_bad_commands_refused() -> None:
    team = MujocoTeam(build_scene(SceneConfig(n_robots=2)), noise=SensorNoise.off())
    team.apply(np.full((2, 7), 1e4))
    assert team.clip_count == 1
    np.testing.assert_allclose(team.data.ctrl[team._act[0]], [176, 176, 100, 100, 100, 30, 30])
    with pytest.raises(StepError, match="shape"):
        team.apply(np.zeros((3, 7)))
    with pytest.raises(StepError, match="NaN"):
        team.apply(np.full((2, 7), np.nan))


def test_reset_returns_to_home_at_time_zero() -> None:
    team = MujocoTeam(build_scene(SceneConfig(n_robots=2)), noise=SensorNoise.off())
    q_home = team.observe().q
    for _ in range(50):
        team.apply(np.full((2, 7), 2.0))
        team.step()
    assert team.observe().t == pytest.approx(0.05)
    assert not np.allclose(team.observe().q, q_home)
    team.reset()
    obs = team.observe()
    assert obs.t == 0.0
    np.testing.assert_allclose(obs.q, q_home, atol=1e-12)
    np.testing.assert_allclose(obs.dq, 0.0)
    assert np.all(team.pad_contact_forces() == 0.0)
