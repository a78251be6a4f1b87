"""Failures are said in the summary and, with ``--check``, in the exit code."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from host.cli import experiment as cmd
from host.experiments import judge, runner


def _args(tmp_path: Path, check: bool) -> argparse.Namespace:
    return argparse.Namespace(name="i", robots=2, json=False, out=tmp_path, seed=0,
                              viewer=False, duration=None, no_noise=False, no_progress=True,
                              check=check)


def _fake(fails: list[str]):
    def run_experiment(cfg, out_dir=None, progress=None):
        return {"goals": {"no_drop": not fails}, "failures": fails, "ok": not fails,
                "_series": {}}
    return run_experiment


@pytest.mark.parametrize("check,fails,code", [
    (True, ["the object was dropped"], 1), (False, ["the object was dropped"], 0),
    (True, [], 0)])
def test_check_sets_the_exit_code(monkeypatch, tmp_path, capsys, check, fails, code) -> None:
    monkeypatch.setattr(runner, "run_experiment", _fake(fails))
    assert cmd.run(_args(tmp_path, check)) == code
    err = capsys.readouterr().err
    if fails:
        assert "FAILED: experiment (i) N=2: the object was dropped" in err
    else:
        assert "ok" in err


def test_failures_name_each_problem() -> None:
    res = {"object_dropped": True, "pad_contact_lost_s": 0.12, "pad_force_min_held": 0.0,
           "target_reached": False, "target_error_m": 0.17, "target_error_rad": 0.0,
           "manipulation_error_mean": 9e-3}
    f = judge.failures("iii", res)
    text = " | ".join(f)
    assert "dropped" in text and "lost contact" in text and "target missed" in text
    assert "goal manipulation_error_mean missed" in text
    ok = {"object_dropped": False, "pad_contact_lost_s": 0.0, "target_reached": True,
          "manipulation_error_mean": 1e-3}
    assert judge.failures("iii", ok) == []


def _iii_series(lost_from: float, lost_to: float, n: int = 4, dt: float = 1e-3) -> dict:
    """A synthetic (iii) run: 0.1 s approach, 0.05 s impact, 2 s window off the table; pad 0
    at 0 N from lost_from to lost_to [s after the latch]."""
    import numpy as np

    from host.experiments.config import PHASE_WINDOW

    t = np.arange(0.0, 2.15, dt)
    ph = np.where(t < 0.1, -1, np.where(t < 0.15, 0, PHASE_WINDOW))
    pf = np.full((t.size, n), 4.0)
    rel = t - 0.15
    pf[(ph == PHASE_WINDOW) & (rel >= lost_from) & (rel < lost_to), 0] = 0.0
    e = np.zeros((t.size, n - 1))
    return {"t": t, "phase": ph, "held": ph == PHASE_WINDOW, "on_support": ph < PHASE_WINDOW,
            "obj_z": np.full(t.size, 0.7), "obj_offset": np.zeros(t.size), "pad_force": pf,
            "v_r": e, "v_r_d": e.copy(), "squeeze": np.full(t.size, 4.0),
            "margin": np.ones(t.size)}


def test_iii_judges_the_hold_after_the_impact_and_reports_the_bounce() -> None:
    from host.experiments import judge
    from host.experiments.config import IMPACT_WINDOW, ExperimentConfig

    cfg = ExperimentConfig(name="iii", n_robots=4)
    bounce = judge.measure(cfg, _iii_series(0.0, 0.045), 1e-3)  # right after the latch
    assert bounce["pad_contact_lost_impact_s"] == pytest.approx(0.045, abs=2e-3)
    assert bounce["pad_contact_lost_s"] == 0.0
    assert not any("lost contact" in f for f in judge.failures("iii", bounce))
    late = judge.measure(cfg, _iii_series(IMPACT_WINDOW + 0.3, IMPACT_WINDOW + 0.32), 1e-3)
    assert late["pad_contact_lost_impact_s"] == 0.0
    assert late["pad_contact_lost_s"] == pytest.approx(0.02, abs=2e-3)
    assert any("lost contact" in f for f in judge.failures("iii", late))


def test_a_few_milliseconds_of_chatter_are_reported_not_judged() -> None:
    import numpy as np

    from host.experiments import judge, metrics
    from host.experiments.config import PAD_LOSS_MIN_S, ExperimentConfig

    m = np.zeros((12, 2), dtype=bool)
    m[2:5, 0] = True  # 3 samples
    m[6:12, 1] = True  # 6 samples, to the end
    np.testing.assert_array_equal(metrics.long_runs(m, 4)[:, 0], np.zeros(12, dtype=bool))
    np.testing.assert_array_equal(metrics.long_runs(m, 4)[:, 1], m[:, 1])
    np.testing.assert_array_equal(metrics.long_runs(m, 3), m)

    cfg = ExperimentConfig(name="iii", n_robots=4)
    dip = PAD_LOSS_MIN_S * 0.4  # 4 ms at the default 10 ms
    r = judge.measure(cfg, _iii_series(1.0, 1.0 + dip), 1e-3)
    assert r["pad_contact_lost_s"] == 0.0
    assert r["pad_contact_chatter_s"] == pytest.approx(dip, abs=1.5e-3)
    assert not any("lost contact" in f for f in judge.failures("iii", r))
