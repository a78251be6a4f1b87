"""Wrist F/T noise and bias reach the controller, the seed changes the run, and the grasp
procedure survives 1 N of noise and a 2 N bias (the pads' true contact forces decide)."""

from __future__ import annotations

import numpy as np

from host.experiments.config import ExperimentConfig
from host.experiments.runner import run_experiment
from sim.team.mujoco_team import SensorNoise

SHORT = dict(name="ii", n_robots=2, duration=0.5, prelude=0.6, settle=0.3)
HARSH = SensorNoise(force_std=1.0, torque_std=0.05, force_bias=2.0, torque_bias=0.1)


def _run(seed: int, **kw) -> dict:
    return run_experiment(ExperimentConfig(seed=seed, ft_noise=HARSH, **{**SHORT, **kw}))


def test_grasp_survives_1N_noise_and_2N_bias_and_the_seed_matters() -> None:
    a, b = _run(0), _run(1)
    for r in (a, b):
        assert r["contact_detected_on_touch"] is True  # not fired in free air
        assert not r["object_dropped"] and r["pad_contact_lost_s"] == 0.0
        # the true (MuJoCo) normal forces, not the sensor, are 15 N ± 25 %
        assert all(11.25 < f < 18.75 for f in r["pad_force_mean_per_pad"])
        assert max(r["ft_tare_force_n"]) > 0.5  # a bias of the order of 2 N was tared away
    # the noise feeds the controller (tare, contact timing, load compensation): runs differ
    sa, sb = a["_series"], b["_series"]
    n = min(len(sa["t"]), len(sb["t"]))
    assert not np.allclose(sa["v_c"][-n:], sb["v_c"][-n:], rtol=0, atol=1e-9)
    # and the same seed repeats exactly
    c = _run(0)
    np.testing.assert_array_equal(c["_series"]["v_c"], sa["v_c"])
