"""Every scene compiles and steps with no MuJoCo warning; the home pose is where it should be."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim.team.errors import SceneError
from sim.team.scene import SceneConfig, build_scene


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_scene_compiles_and_steps_without_warnings(n: int) -> None:
    scene = build_scene(SceneConfig(n_robots=n))
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    act = np.array([m.actuator(f"{p}tau{k + 1}").id for p in scene.prefixes for k in range(7)])
    dof = np.array([m.jnt_dofadr[m.actuator_trnid[a, 0]] for a in act])
    for _ in range(1000):  # 0.5 s: gravity compensation holds the arms, the object sits
        mujoco.mj_forward(m, d)
        d.ctrl[act] = d.qfrc_bias[dof]
        mujoco.mj_step(m, d)
    counts = {mujoco.mjtWarning(k).name: int(d.warning[k].number)
              for k in range(int(mujoco.mjtWarning.mjNWARNING))}
    assert all(c == 0 for c in counts.values()), counts
    assert np.all(np.isfinite(d.qpos))
    # the object rests on the table, the arms have not moved
    assert abs(d.body("object").xpos[2] - scene.config.object_height) < 2e-3
    assert np.max(np.abs(d.qvel[dof])) < 1e-3


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_home_pose_faces_object_at_gap(n: int) -> None:
    cfg = SceneConfig(n_robots=n)
    scene = build_scene(cfg)
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    centre = np.array([0.0, 0.0, cfg.object_height])
    for i, pre in enumerate(scene.prefixes):
        tip = d.site(f"{pre}ee").xpos
        z = d.site(f"{pre}ee").xmat.reshape(3, 3)[:, 2]
        assert np.linalg.norm(tip - scene.targets[i]) < 2e-4
        inward = (centre - tip) / np.linalg.norm(centre - tip)
        assert z @ inward > 1 - 1e-5  # tool z = inward normal n̂_i
        theta = cfg.base_angles()[i]
        assert abs(np.linalg.norm(tip[:2]) - cfg.surface_distance(theta) - cfg.gap) < 2e-4
        lo, hi = m.jnt_range[[m.joint(f"{pre}A{k + 1}").id for k in range(7)]].T
        assert np.all(scene.q_home[i] > lo) and np.all(scene.q_home[i] < hi)


def test_only_pads_object_table_collide() -> None:
    m = build_scene(SceneConfig(n_robots=2)).model
    colliding = {
        m.geom(g).name for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]
    }
    assert colliding == {"floor", "table", "object", "r0_pad", "r1_pad"}
    pad = m.geom("r0_pad")
    assert int(pad.condim[0]) in (4, 6) and pad.friction[1] > 0  # torsional friction


@pytest.mark.parametrize(
    ("field", "value"), [("n_robots", 1), ("n_robots", 9), ("object_mass", 0.0),
                         ("timestep", 2e-3), ("object_shape", "sphere")]
)
def test_bad_config_is_refused(field: str, value: object) -> None:
    with pytest.raises(SceneError, match=field):
        SceneConfig(**{field: value})


def test_default_object_is_a_box_up_to_four_arms_and_a_cylinder_beyond() -> None:
    assert [SceneConfig(n_robots=n).shape for n in (2, 4, 5, 8)] == \
        ["box", "box", "cylinder", "cylinder"]
    assert SceneConfig(n_robots=8, object_shape="box").shape == "box"
    # a cylinder's surface is at its radius in every direction
    assert SceneConfig(n_robots=6).surface_distance(0.3) == pytest.approx(0.1)
