"""The felt force against the emulated finger's ground truth (host.experiments.felt_truth):
the join of recorded States with the truth rows, and the figures, on synthetic data whose
answer is known — a finger that gets 10 % less than asked shows a −10 % bias, a truth file of
another run (same seqs, other device times) joins nothing, and no truth file is said, never
filled in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pi_thimble.emulator.truth import TruthRow, format_header, format_row, read_truth

from host.experiments import felt_truth, session_report
from host.experiments.felt_truth import NO_TRUTH, FeltSamples

T0 = 1000.0  # the device clock at seq 0 [s]


def truth_file(path: Path, n: int, force: Any, *, t0: float = T0, device_id: int = 1) -> Path:
    """A truth file of n States at 100 Hz (seq k at t0 + k/100), true force ``force(k)``."""
    rows = [TruthRow(k, t0 + k / 100.0, t0 + k / 100.0, float(force(k)), float(force(k)),
                     0.004, 0.001, True) for k in range(n)]
    path.write_text(format_header({"device_id": device_id, "seed": 0,
                                   "finger_stiffness_n_m": 1000})
                    + "".join(format_row(r) for r in rows))
    return path


def samples(seqs: np.ndarray, asked: float = 2.0, estimate: float = 2.0) -> FeltSamples:
    seqs = np.asarray(seqs, float)
    return FeltSamples(seqs, T0 + seqs / 100.0, np.full(seqs.shape, estimate),
                       np.full(seqs.shape, asked))


def test_ten_percent_under_force_is_a_minus_ten_percent_bias(tmp_path: Path) -> None:
    truth = read_truth(truth_file(tmp_path / "t.csv", 500, lambda k: 1.8))  # 0.9 × 2 N
    # the 100 Hz ticks repeat a State now and then (no new one arrived): the same row
    seqs = np.r_[np.arange(100, 400), [399, 399]]
    m = felt_truth.metrics({"thumb": samples(seqs)}, {"thumb": truth})
    assert m["felt_force_true_bias_pct"] == pytest.approx(-10.0, abs=1e-6)
    assert m["felt_force_true_bias"] == pytest.approx(-0.2, abs=1e-6)
    assert m["felt_force_true_error_rms_pct"] == pytest.approx(10.0, abs=1e-6)
    assert m["felt_force_true_error_max"] == pytest.approx(0.2, abs=1e-6)
    assert m["felt_force_true_mean"] == pytest.approx(1.8, abs=1e-6)
    # the device said 2 N where the finger felt 1.8 N: its estimate is 11.1 % high
    assert m["felt_force_estimate_bias_pct"] == pytest.approx(100 * 0.2 / 1.8, abs=1e-6)
    assert m["felt_force_truth_coverage"] == 1.0
    per = m["felt_force_truth_per_thimble"]["thumb"]
    assert per["joined"] == 302 and per["finger_stiffness_n_m"] == 1000.0
    assert "302 of 302 States joined" in m["felt_force_truth"]
    assert "bias -0.200 N (-10.0 %)" in felt_truth.summary_line(m)


def test_the_join_is_exact_per_state(tmp_path: Path) -> None:
    # the true force differs per State: only the row of each State's own seq gives 0 error
    truth = read_truth(truth_file(tmp_path / "t.csv", 300, lambda k: 1.0 + 0.01 * k))
    seqs = np.arange(0, 300)
    smp = FeltSamples(seqs.astype(float), T0 + seqs / 100.0, 1.0 + 0.01 * seqs,
                      1.0 + 0.01 * seqs)
    m = felt_truth.metrics({"index": smp}, {"index": truth})
    assert m["felt_force_true_error_rms"] == pytest.approx(0.0, abs=1e-6)
    assert m["felt_force_estimate_error_rms"] == pytest.approx(0.0, abs=1e-6)
    # one State later in the file would be an error of 0.01 N everywhere
    shifted = FeltSamples(smp.seq[:-1] + 1, smp.t_device[:-1] + 0.01, smp.estimate[:-1],
                          smp.asked[:-1])
    assert felt_truth.metrics({"index": shifted}, {"index": truth})[
        "felt_force_true_error_rms"] == pytest.approx(0.01, abs=1e-6)


def test_another_runs_truth_joins_nothing_and_no_truth_is_said(tmp_path: Path) -> None:
    old = read_truth(truth_file(tmp_path / "old.csv", 500, lambda k: 2.0, t0=50.0))
    m = felt_truth.metrics({"thumb": samples(np.arange(100, 400))}, {"thumb": old})
    assert m["felt_force_true_error_rms"] is None and m["felt_force_true_bias_pct"] is None
    assert m["felt_force_truth"].startswith("no ground truth")
    assert m["felt_force_truth_coverage"] == 0.0

    none = felt_truth.metrics({"thumb": samples(np.arange(100, 400))}, {})
    assert none["felt_force_truth"] == NO_TRUTH
    assert all(none[k] is None for k in felt_truth.TRUTH_KEYS)
    assert NO_TRUTH in felt_truth.summary_line(none)

    missing = felt_truth.load_truths({"thumb": tmp_path / "nope.csv"})
    m = felt_truth.metrics({"thumb": samples(np.arange(10))}, missing)
    assert m["felt_force_truth"].startswith("no ground truth: thumb: no truth file")
    assert m["felt_force_true_error_rms"] is None


def recording(n: int = 400) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """A synthetic recording: 200 Hz control ticks, approach then carry (the manipulation
    window); one thimble at 100 Hz asked 2 N, reporting 2 N, seq k at T0 + k/100."""
    st, th, cmd = [], [], []
    for k in range(n):
        t = k / 200.0
        phase = "approach" if k < n // 4 else "carry"
        st.append((t, {"t": t, "v_c": [0.0] * 6, "v_c_d": [0.0] * 6, "phase": phase,
                       "engaged": phase == "carry", "squeeze_mean": 12.0, "sigma": 12.0,
                       "p_c": [0.5, 0.0, 0.3], "frozen": False}))
        if k % 2 == 0:
            q = k // 2
            th.append((t, {"seq": q, "t_device": T0 + q / 100.0, "force": 2.0, "mode": 1,
                           "force_max": 3.4, "feedback_lost": False}))
            cmd.append((t, {"force_asked": 2.0, "clipped": False, "d": 0.004}))
    return {"/subtask/state": st, "/session/info": [(0.0, {})],
            "/thimble/thumb/state": th, "/thimble/thumb/command": cmd}


def test_the_report_takes_the_window_of_the_fsr_figure(tmp_path: Path) -> None:
    # 10 % under-force in the carry; far off (0.5 N) before it, in the approach, which the
    # FSR-based figure leaves out and so must the true one
    path = truth_file(tmp_path / "thumb.csv", 200, lambda q: 0.5 if q < 50 else 1.8)
    s = session_report.series(recording())
    m = session_report.metrics(s, {"thumb": path})
    assert m["felt_force_error_rms"] == pytest.approx(0.0, abs=1e-6)  # FSR: all is well
    assert m["felt_force_true_bias_pct"] == pytest.approx(-10.0, abs=0.01)
    assert m["felt_force_true_error_rms_pct"] == pytest.approx(10.0, abs=0.01)
    assert m["truth_files"] == {"thumb": str(path)}
    real = session_report.metrics(s)  # a real device: said, and nothing filled in
    assert real["felt_force_truth"] == NO_TRUTH and real["felt_force_true_error_rms"] is None
