"""Rendering within what a thimble can render, the load-free squeeze, and hand rotation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.controller.mappings import (
    ThimbleLimits,
    fingertip_grasp_matrix,
    internal_force,
    internal_force_load_free,
    normals,
)
from host.controller.rendering import (
    closing_scale,
    force_command,
    pose_squeeze_limit,
    squeeze_limit,
)
from host.operators.base import HandPose, OperatorSample

S_H = 4.7 / 30.0


# ------------------------------------------------------------------ force commands

def test_force_command_asks_s_h_norm_with_the_mappings_tilt() -> None:
    rf = force_command(np.array([0.0, 0.0, 12.0]), S_H, ThimbleLimits(), force_max=3.0)
    assert rf.asked_n == pytest.approx(12.0 * S_H) and rf.target_n == rf.asked_n
    assert (rf.alpha, rf.beta, rf.saturated) == (0.0, 0.0, False)
    rf = force_command(np.array([3.0, 0.0, 12.0]), S_H, ThimbleLimits(), force_max=None)
    assert rf.alpha == pytest.approx(math.atan(3.0 / 12.0))
    assert rf.asked_n == pytest.approx(S_H * math.hypot(3.0, 12.0))


def test_force_command_saturates_with_a_flag_and_never_pulls() -> None:
    rf = force_command(np.array([0.0, 0.0, 30.0]), S_H, ThimbleLimits(), force_max=2.0)
    assert rf.target_n == 2.0 and rf.asked_n == pytest.approx(30.0 * S_H) and rf.saturated
    rf = force_command(np.array([0.0, 0.0, -5.0]), S_H, ThimbleLimits(), force_max=2.0)
    assert rf.target_n == 0.0 and rf.saturated  # a pull cannot be rendered: flagged
    rf = force_command(np.array([0.0, 0.0, 5.0]), S_H, ThimbleLimits(), force_max=0.0)
    assert rf.target_n == 0.0 and rf.saturated  # no finger sensed: nothing pressed
    rf = force_command(np.array([np.nan, 0.0, 5.0]), S_H, ThimbleLimits(), force_max=2.0)
    assert rf.target_n == 0.0 and rf.saturated


def test_squeeze_limit_and_closing_scale() -> None:
    assert squeeze_limit([3.4, 2.0, None, 0.0], S_H) == pytest.approx(2.0 / S_H)
    assert squeeze_limit([None], S_H) == math.inf
    assert pose_squeeze_limit(ThimbleLimits(d_max=0.005), S_H, 0.002, 0.0005) == pytest.approx(
        14.36, abs=0.01)  # the default mapping's 14.4 N
    smax = 20.0
    xs = np.linspace(0.0, 25.0, 251)
    g = [closing_scale(x, smax) for x in xs]
    assert all(a >= b for a, b in zip(g, g[1:], strict=False))  # monotone
    assert closing_scale(17.9, smax) == 1.0 and closing_scale(20.0, smax) == 0.0
    assert closing_scale(19.0, smax) == pytest.approx(0.5)
    assert closing_scale(10.0, math.inf) == 1.0 and closing_scale(math.nan, smax) == 1.0


# ------------------------------------------------------------------ the load out of σ

def _grasp(n: int, r: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    ang = 2 * np.pi * np.arange(n) / n
    p = np.stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 0.8)], axis=1)
    return p, normals(p, p.mean(axis=0))


@pytest.mark.parametrize("n", [2, 3, 4])
@pytest.mark.parametrize("mass", [0.25, 0.5, 1.0, 2.0])
def test_load_free_sigma_is_the_squeeze_whatever_the_load_and_its_split(n, mass) -> None:
    rng = np.random.default_rng(n * 10 + int(mass * 4))
    p, nh = _grasp(n)
    squeeze = 12.0
    # forces ON the end effectors: the object pushes each outward with the squeeze, and the
    # object's weight (plus an acceleration and a lever) is carried in an uneven split
    f = squeeze * nh
    w = rng.uniform(0.2, 1.0, n)  # the weight, carried unevenly by the pads
    f = f + np.outer(w / w.sum(), [0.0, 0.0, -mass * 9.81])
    f = f + mass * np.array([0.3, -0.2, 0.5]) / n  # inertia, shared evenly
    tau = rng.normal(0.0, 0.2, (n, 3))  # contact torques (not squeeze)
    h_m = np.concatenate([f, tau], axis=1)
    assert internal_force_load_free(h_m, p, nh) == pytest.approx(squeeze, abs=1e-9)
    # a load that is a pure net wrench of any kind is in range(Gᵀ): adding it changes nothing
    G = fingertip_grasp_matrix(p - p.mean(axis=0))
    extra = np.linalg.pinv(G) @ np.array([1.0, -2.0, -mass * 9.81, 0.05, 0.02, -0.01])
    h2 = h_m.copy()
    h2[:, :3] += extra.reshape(n, 3)
    assert internal_force_load_free(h2, p, nh) == pytest.approx(squeeze, abs=1e-9)


def test_an_uneven_push_along_the_normals_is_squeeze() -> None:
    p, nh = _grasp(2)
    f = 12.0 * nh + np.outer([1.0, 0.0], 2.0 * nh[0])  # pad 1 pushed 2 N harder
    h_m = np.concatenate([f, np.zeros((2, 3))], axis=1)
    # 1 N of it is net force (the object accelerates), 1 N more squeeze at each pad
    assert internal_force_load_free(h_m, p, nh) == pytest.approx(13.0, abs=1e-9)
    assert internal_force(((h_m[0] - h_m[1]) / 2).reshape(1, 6), nh) == pytest.approx(13.0)


# ------------------------------------------------------------------ hand rotation

def test_a_tracked_hand_frames_rotation_reaches_the_cooperative_command() -> None:
    """(26)–(29): ω_vo is the hand frame's angular velocity when it is tracked."""
    from host.controller import quaternion as quat
    from host.operators.scripted import ScriptedOperator, ScriptedParams
    from host.session.config import SessionConfig
    from host.session.loop import TeleopSession
    from host.session.operator_part import OperatorInputs
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6))))
    sess = TeleopSession(team, ScriptedOperator(ScriptedParams(), threaded=False), {},
                         SessionConfig(realtime=False))
    sess.source.start()
    sess.setup()
    inp = OperatorInputs(engaged=True, sigma_lf=float("nan"), sigma_max=float("inf"))
    omega = np.array([0.05, -0.1, 0.3])  # [rad/s]
    tips = np.array([[0.0, -0.04, 1.0], [0.0, 0.04, 1.0]])
    dt = 0.01
    for k in range(200):
        t = k * dt
        q = quat.from_rotvec(omega * t)
        s = OperatorSample(t=t, fingertips=tips, fingertip_names=("thumb", "index"),
                           valid_mask=np.ones(2, bool), seq=k, t_rx=t,
                           hand_pose=HandPose(np.array([0.0, 0.0, 1.0]), q))
        cmd = sess.operator.forward(t, s, np.zeros((2, 3)), inp)
    assert cmd.v_c[3:] == pytest.approx(omega, abs=1e-3)
    assert cmd.v_c[:3] == pytest.approx(np.zeros(3), abs=1e-9)
    sess.source.close()


# ------------------------------------------------------------------ keep-alive

def test_command_keeper_bridges_short_stalls_only() -> None:
    from host.session.keepalive import CommandKeeper

    now = [0.0]
    sent: list[float] = []
    k = CommandKeeper(period_s=0.02, max_age_s=0.25, clock=lambda: now[0])
    with k.lock:
        k.sent("index", lambda: sent.append(now[0]))
    for t in (0.01, 0.019):  # the loop is on time: nothing re-sent
        now[0] = t
        assert k.step() == 0
    for t in (0.03, 0.04, 0.05, 0.1, 0.24):  # a stall: re-sent at most every period
        now[0] = t
        k.step()
    assert sent == [0.03, 0.05, 0.1, 0.24]
    now[0] = 0.3  # the loop's last command is too old: the devices may go SAFE
    assert k.step() == 0 and k.resent == 4
