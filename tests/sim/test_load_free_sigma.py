"""The squeeze the session renders, σ, against the true squeeze (the pads' contact normal
forces in MuJoCo) while the team holds objects of 0.25–2 kg: the load is not rendered."""

from __future__ import annotations

import numpy as np
import pytest

MASSES = [0.25, 1.0, 2.0]


def _hold(mass: float, tmp_path) -> dict:
    from host.controller.mappings import internal_force
    from host.experiments.session_report import series
    from host.operators.scripted import PhaseDurations, ScriptedOperator, ScriptedParams
    from host.recording.recorder import Recorder, read_recording
    from host.session.config import SessionConfig
    from host.session.loop import TeleopSession
    from sim.team.mujoco_team import MujocoTeam, SensorNoise
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6),
                                              object_mass=mass)), noise=SensorNoise.off())
    dur = PhaseDurations(approach=0.3, close=1.5, lift=1.5, carry=1.0, place=1.0, open=1.0)
    op = ScriptedOperator(ScriptedParams(durations=dur), threaded=False)
    path = tmp_path / f"hold_{mass}.mcap"
    with Recorder(path) as rec:
        TeleopSession(team, op, {}, SessionConfig(realtime=False, duration_s=3.3),
                      recorder=rec).run()
    op.close()
    r = read_recording(path)
    s = series(r)
    held = (s["phase"] == "lift") & (s["t"] >= 2.6) & ~s["on_support"]
    assert held.sum() > 50, "the object was not held off its support"
    true = np.mean(s["pad_forces"][held])
    n_in = np.asarray(s["info"]["normals_inward"], float)
    st = [m for _, m in r["/subtask/state"]]
    old = np.array([internal_force(np.asarray(m["h_r_m"], float), -n_in) for m in st])
    return {"true": float(true), "sigma": float(np.mean(s["sigma"][held])),
            "sigma_32": float(np.mean(old[held]))}


@pytest.mark.parametrize("mass", MASSES)
def test_rendered_sigma_is_the_true_squeeze_not_the_weight(mass, tmp_path) -> None:
    r = _hold(mass, tmp_path)
    assert r["true"] > 2.0
    assert r["sigma"] == pytest.approx(r["true"], rel=0.03), r
