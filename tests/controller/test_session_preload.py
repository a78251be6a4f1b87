"""The teleoperation session uses the control layer's moment-free squeeze preload (N >= 3):
every pad carries at least a third of the mean squeeze (true MuJoCo contact forces). Without
it, at N = 6 one pad carried nothing (measured 4.8/3.2/9.8/7.5/9.0/0 N against
6.9/8.3/7.1/6.5/5.8/3.9 N with it, same script)."""

from __future__ import annotations

import numpy as np

from host.operators.scripted import PhaseDurations, ScriptedOperator, ScriptedParams
from host.session.config import SessionConfig
from host.session.loop import TeleopSession


def pad_forces_after_close(n: int) -> np.ndarray:
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=n, table_size=(0.6, 0.6))))
    params = ScriptedParams(durations=PhaseDurations(approach=0.3, close=1.2, lift=0.6,
                                                     carry=1.0, place=1.0, open=1.0))
    TeleopSession(team, ScriptedOperator(params, threaded=False), {},
                  SessionConfig(realtime=False, duration_s=2.0)).run()
    return team.pad_contact_forces()


def test_session_preload_gives_every_pad_a_third_of_the_mean() -> None:
    f = pad_forces_after_close(6)
    assert f.min() >= f.mean() / 3.0, f


def grasp_error_after_close(n: int, **cfg: float) -> np.ndarray:
    """The controller's cooperative position error p_c − p_c^d [m] after a 2 s close on the
    object resting on its support (the object itself does not move)."""
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=n, table_size=(0.6, 0.6))))
    params = ScriptedParams(durations=PhaseDurations(approach=0.3, close=2.0, lift=0.6,
                                                     carry=1.0, place=1.0, open=1.0))
    s = TeleopSession(team, ScriptedOperator(params, threaded=False), {},
                      SessionConfig(realtime=False, duration_s=2.3, **cfg))
    s.run()
    out = s.control.out
    assert out is not None
    return np.asarray(out.e_c[:3])


def test_session_squeezes_purely_and_the_grasp_estimate_stays_put() -> None:
    """The closing command (30) turned into a pure squeeze on the object (squeeze_shape_n):
    at N = 6 the end pads no longer slide round the object, so the grasp estimate stays where
    it was latched (measured 0.08 mm; 2.8 mm with the plain closing pattern, same script)."""
    shaped = np.linalg.norm(grasp_error_after_close(6))
    plain = np.linalg.norm(grasp_error_after_close(6, squeeze_shape_n=1e12))
    assert shaped < 0.5e-3, shaped
    assert plain > 3 * shaped, (plain, shaped)
