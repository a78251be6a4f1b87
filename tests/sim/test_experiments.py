"""Short runs of the paper's experiments, their metrics and the CLI (the full runs are in
scripts/run_experiments.py; this file keeps to a few seconds of sim time per run)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from host.controller.grasp import closing_pattern, squeeze_moments, squeeze_pattern
from host.experiments import metrics
from host.experiments.config import ExperimentConfig, ExperimentError, profile_i, profile_ii
from host.experiments.judge import goal_check
from host.experiments.runner import run_experiment

SHORT = dict(prelude=1.0, settle=0.5)


def test_experiment_i_short_run_holds_and_tracks(tmp_path: Path) -> None:
    res = run_experiment(ExperimentConfig(name="i", n_robots=2, duration=2.5, **SHORT),
                         out_dir=tmp_path)
    assert res["object_dropped"] is False
    peak = res["velocity_error_peak"]
    # the paper's spikes are 5.2e-3 (y) and 4.4e-3 (z) m/s; ours must stay below them
    assert peak[1] < 5.2e-3 and peak[2] < 4.4e-3
    assert all(math.isfinite(x) for x in res["velocity_error_mean"])
    assert res["relative_velocity_error_rms"] < 5e-3
    assert res["mujoco_warnings"] == {}
    assert Path(res["figure"]).stat().st_size > 10_000
    s = res["_series"]
    assert s["t"][-1] == pytest.approx(2.5, abs=2e-3)
    win = s["phase"] == 1  # the paper's window: the profile; before it the whole run after
    assert s["t"][0] < -1.0 and np.all(s["t"][win] > 0)  # the grasp (lift-off, prelude move)
    np.testing.assert_allclose(s["v_c_d"][win, 1], 0.07 * np.sin(2 * np.pi * s["t"][win] / 16),
                               atol=1e-9)
    assert res["paper_window_s"] == pytest.approx(2.5, abs=2e-3)
    # the lift-off is in the whole run, not in the window: its error is larger
    assert res["velocity_error_peak_whole_run"][2] > res["velocity_error_peak"][2]
    assert res["target_reached"] is True and res["target_error_m"] < 0.02
    assert res["pad_contact_lost_s"] == 0.0 and min(res["pad_force_mean_per_pad"]) > 10


def test_experiment_iii_short_run_grasps_with_squeeze() -> None:
    res = run_experiment(ExperimentConfig(name="iii", n_robots=2, duration=1.0))
    assert res["object_dropped"] is False
    assert 10.0 < res["internal_force_mean"] < 25.0  # the held squeeze (15 N set point)
    # the wrist sensors (h_m, noise on) agree with the contact forces MuJoCo computed
    assert abs(res["internal_force_mean"] - res["pad_force_mean"]) < 1.5
    assert res["manipulation_error_mean"] < 2.6e-3
    assert res["approach_error_peak"] <= 0.1 + 1e-6  # the 0.1 m/s step of the pair


def test_experiment_iii_six_arms_load_every_pad() -> None:
    """With six pads every one approaches until it touches (the first impact does not end the
    others' approach) and the hold shares the default squeeze, 30 N / 6 = 5 N, evenly."""
    cfg = ExperimentConfig(name="iii", n_robots=6, duration=1.0)
    assert cfg.squeeze_per_pad == pytest.approx(5.0) and cfg.impact_force_iii == 10.0
    res = run_experiment(cfg)
    assert res["object_shape"] == "cylinder"
    assert res["object_dropped"] is False and res["pad_contact_lost_s"] == 0.0
    per_pad = np.asarray(res["pad_force_mean_per_pad"])
    assert np.all(np.abs(per_pad - 5.0) < 1.5), per_pad


def test_goal_check_reads_bounds() -> None:
    ok = {"velocity_error_mean": [0.0, 1e-5, -7e-5], "velocity_error_peak": [0, 1e-3, 1e-3],
          "object_dropped": False, "target_reached": True}
    assert all(goal_check("i", ok).values())
    assert goal_check("i", dict(ok, target_reached=False))["target_reached"] is False
    bad = dict(ok, velocity_error_mean=[0.0, -3e-5, 0.0])
    assert goal_check("i", bad)["velocity_error_mean"] is False


def test_profiles_are_the_papers() -> None:
    t = np.arange(0, 16, 1e-3)
    v = np.array([profile_i(x)[0] for x in t])
    assert np.max(v[:, 1]) == pytest.approx(0.07, rel=1e-4)
    assert abs(np.sum(v[:, 1]) * 1e-3) < 1e-6  # one full period of y: back to the start
    assert abs(np.sum(v[:, 2]) * 1e-3) < 1e-6
    w, dw = profile_ii(1.5)
    assert w[5] == pytest.approx(-0.07) and dw[5] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_squeeze_pattern_presses_every_pad_along_its_normal(n: int) -> None:
    th = np.pi / 2 + 2 * np.pi * np.arange(n) / n
    n_hat = -np.stack([np.cos(th), np.sin(th), np.zeros(n)], axis=1)  # inward normals
    h_r = 15.0 * squeeze_pattern(n_hat)  # (N−1, 3)
    # h = J_rᵀ h_r (translational rows of (14)): pad i gets h_r,i − h_r,i−1
    h = np.zeros((n, 3))
    h[:-1] += h_r
    h[1:] -= h_r
    np.testing.assert_allclose(h, 15.0 * n_hat, atol=1e-12)
    # the closing pattern moves each pad along its own normal
    np.testing.assert_allclose(closing_pattern(n_hat)[0], n_hat[0] - n_hat[1])


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_squeeze_with_moments_leaves_no_moment_on_any_pad(n: int) -> None:
    from host.controller.subtasks import J_r_dense

    th = np.pi / 2 + 2 * np.pi * np.arange(n) / n
    u = np.stack([np.cos(th), np.sin(th), np.zeros(n)], axis=1)
    n_hat = -u
    r = 0.1 * u + np.array([0.0, 0.0, 0.004])  # offsets from a centre slightly below the pads
    h_r = 15.0 * np.hstack([squeeze_pattern(n_hat), squeeze_moments(n_hat, r)])  # (N−1, 6)
    h = (J_r_dense(r[:-1] - r[1:]).T @ h_r.reshape(-1)).reshape(n, 6)  # J_rᵀ h_r of (14)
    np.testing.assert_allclose(h[:, :3], 15.0 * n_hat, atol=1e-12)
    np.testing.assert_allclose(h[:, 3:], 0.0, atol=1e-12)
    if n == 2:  # the pair line is the squeeze: no moment is needed
        np.testing.assert_allclose(squeeze_moments(n_hat, r), 0.0, atol=1e-12)
    else:  # without the moments J_rᵀ would hand the pads yaw moments
        h0 = J_r_dense(r[:-1] - r[1:]).T @ np.hstack(
            [15.0 * squeeze_pattern(n_hat), np.zeros((n - 1, 3))]).reshape(-1)
        assert np.max(np.abs(h0.reshape(n, 6)[:, 5])) > 0.5  # [N m]


def test_grasp_squeeze_is_even_for_four_arms() -> None:
    from host.experiments import runner

    cfg = ExperimentConfig(name="ii", n_robots=4, **SHORT)
    run = runner._Run(cfg, cfg.gap, None, 3.0)
    try:
        runner._establish_grasp(run)
        sq = run.squeeze()
        assert np.all(np.abs(sq - cfg.squeeze_per_pad) < 1.5), sq  # every pad near 7.5 N
        assert abs(run.out.e_c[5]) < 3e-3  # the squeeze does not yaw the team [rad]
    finally:
        run.close()


def test_metrics_are_signed_and_drop_is_detected() -> None:
    e = np.array([[1.0, -2.0], [-3.0, 1.0]])
    np.testing.assert_allclose(metrics.signed_mean(e), [-1.0, -0.5])
    np.testing.assert_allclose(metrics.peak(e), [3.0, 2.0])
    np.testing.assert_allclose(metrics.signed_peak(e), [-3.0, -2.0])
    np.testing.assert_allclose(metrics.rms(e), [np.sqrt(5), np.sqrt(2.5)])
    T = 200
    held = np.ones(T, bool)
    z = np.full(T, 0.6)
    off = np.zeros(T)
    f = np.full((T, 2), 15.0)
    sup = np.zeros(T, bool)
    assert not metrics.object_dropped(held, z, off, f, sup, 1e-3)
    f2 = f.copy()
    f2[50:150, 1] = 0.0  # one of two pads off the object for 0.1 s while lifted
    assert metrics.object_dropped(held, z, off, f2, sup, 1e-3)
    assert not metrics.object_dropped(held, z, off, f2, np.ones(T, bool), 1e-3)  # on the table
    f3 = np.full((T, 4), 15.0)
    f3[50:150, 1] = 0.0  # one of four pads off: the other three hold it (reported apart)
    assert not metrics.object_dropped(held, z, off, f3, sup, 1e-3)
    off2 = off.copy()
    off2[-1] = 0.05  # slipped 5 cm out of the grasp
    assert metrics.object_dropped(held, z, off2, f, sup, 1e-3)


def test_bad_config_is_refused() -> None:
    with pytest.raises(ExperimentError, match="name"):
        ExperimentConfig(name="v")
    with pytest.raises(ExperimentError, match="n_robots"):
        ExperimentConfig(n_robots=9)


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli.main", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_cli_prints_one_json_object_and_writes_files(tmp_path: Path) -> None:
    p = _cli("experiment", "iii", "--robots", "2", "--json", "--duration", "0.5",
             "--seed", "3", "--out", str(tmp_path), "--check")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)  # stdout is exactly one JSON object
    for key in ("approach_overshoot", "impact_error_peak", "manipulation_error_mean",
                "internal_force_mean", "object_dropped"):
        assert key in res
    assert res["seed"] == 3 and res["object_dropped"] is False
    assert "%" in p.stderr  # the progress bar went to stderr
    assert (tmp_path / "experiment_iii_n2.png").exists()
    assert json.loads((tmp_path / "experiment_iii_n2.json").read_text())["seed"] == 3


def test_cli_experiment_iv_is_offered(tmp_path: Path) -> None:
    """iv runs through host.experiments.iv (its end-to-end test is in hil_tests)."""
    import host.experiments.iv as iv

    assert callable(iv.run)
    p = _cli("experiment", "--help")
    assert p.returncode == 0 and "iv" in p.stdout
