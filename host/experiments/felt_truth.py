"""The felt force against the emulated finger's ground truth, beside the FSR-based figure.

The session report's ``felt_force_error_*`` (host.experiments.session_report) compares what
each thimble's State reports as ``force`` (the device's own estimate from its FSR) with the
force the mapping asked (F*). An emulated thimble also writes what its finger really felt, one
row per State (``pi_thimble.emulator.truth``, docs/device.md "Ground truth of the emulated
finger"). Here each thimble's recorded States are joined with those rows — by the State's
``seq``, and only where the row's ``t_device`` is the State's too (a file of another run does
not join) — over the very samples of the FSR-based figure (the manipulation window, feedback
not lost), and the same figures are given against the truth:

- ``felt_force_true_error_rms``, ``_max`` [N], ``_rms_pct`` (rms / mean F* of the joined
  samples [%]): the true force against F*;
- ``felt_force_true_bias`` [N], ``_bias_pct`` [%]: mean(true − F*), and over the mean F*;
- ``felt_force_estimate_error_rms`` [N], ``_rms_pct``, ``felt_force_estimate_bias_pct``: the
  device's estimate against the true force (over the mean true force [%]);
- ``felt_force_true_mean`` [N], ``felt_force_truth_coverage`` (joined / window samples),
  ``felt_force_truth_per_thimble`` (the same per thimble, with its file and finger) and
  ``felt_force_truth``: a sentence — ``"no ground truth (real device)"`` when no thimble has
  a truth file; every figure is then None, never a stand-in.

Pure but for reading the files (and :func:`recorded_truth_files`, the recording's metadata):
the report layer is the only host code that reads the truth (docs/architecture.md; the
import-linter contract ``truth-is-for-reports``). The session itself never sees it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from pi_thimble.emulator.truth import Truth, TruthFormatError, read_truth

from host.recording.recorder import read_metadata

__all__ = ["NO_TRUTH", "TRUTH_KEYS", "FeltSamples", "load_truths", "metrics",
           "recorded_truth_files", "summary_line", "truth_metadata", "true_force"]

NO_TRUTH = "no ground truth (real device)"
#: a truth row joins a State only when its t_device is the State's within this [s] (the file
#: keeps 1 µs)
T_DEVICE_TOL_S = 5e-6
#: the recording's metadata key (``session`` record) naming each thimble's truth file
METADATA_KEY = "truth_files"

TRUTH_KEYS = ("felt_force_true_error_rms", "felt_force_true_error_max",
              "felt_force_true_error_rms_pct", "felt_force_true_bias",
              "felt_force_true_bias_pct", "felt_force_true_mean",
              "felt_force_estimate_error_rms", "felt_force_estimate_error_rms_pct",
              "felt_force_estimate_bias_pct", "felt_force_truth_coverage")


@dataclass(frozen=True)
class FeltSamples:
    """One thimble's recorded States in the window of the FSR-based figure (equal lengths)."""

    seq: np.ndarray  #: the State's seq
    t_device: np.ndarray  #: the State's device time [s]
    estimate: np.ndarray  #: the State's ``force``, the device's estimate [N]
    asked: np.ndarray  #: F*, the force the mapping asked at that State [N]


def load_truths(paths: Mapping[str, str | os.PathLike[str]] | None) -> dict[str, Truth | str]:
    """Each thimble's truth file read, by name; a sentence instead where it cannot be."""
    out: dict[str, Truth | str] = {}
    for name, p in (paths or {}).items():
        try:
            out[name] = read_truth(p)
        except FileNotFoundError:
            out[name] = f"no truth file {p}"
        except (OSError, TruthFormatError) as exc:
            out[name] = f"truth file {p} unreadable: {exc}"
    return out


def true_force(seq: np.ndarray, t_device: np.ndarray, truth: Truth,
               tol: float = T_DEVICE_TOL_S) -> np.ndarray:
    """The true force [N] at each State (seq, t_device); NaN where no truth row is that
    State's (another seq, or the same seq at another device time)."""
    rows = truth.by_seq()
    out = np.full(np.shape(seq), math.nan)
    for i, (q, td) in enumerate(zip(np.asarray(seq), np.asarray(t_device), strict=True)):
        if not (math.isfinite(q) and math.isfinite(td)):
            continue
        r = rows.get(int(q))
        if r is not None and abs(r.t_device - td) <= tol:
            out[i] = r.force_n
    return out


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x**2))) if x.size else None


def _pct(x: float | None, ref: float) -> float | None:
    return None if x is None or not ref > 0 else 100.0 * x / ref


def _figures(true: np.ndarray, est: np.ndarray, asked: np.ndarray) -> dict[str, Any]:
    """The figures of joined samples (all finite)."""
    e, d = true - asked, est - true
    a_mean = float(np.mean(asked)) if asked.size else math.nan
    t_mean = float(np.mean(true)) if true.size else math.nan
    rms, bias = _rms(e), (float(np.mean(e)) if e.size else None)
    est_rms, est_bias = _rms(d), (float(np.mean(d)) if d.size else None)
    return {"felt_force_true_error_rms": rms,
            "felt_force_true_error_max": float(np.max(np.abs(e))) if e.size else None,
            "felt_force_true_error_rms_pct": _pct(rms, a_mean),
            "felt_force_true_bias": bias,
            "felt_force_true_bias_pct": _pct(bias, a_mean),
            "felt_force_true_mean": t_mean if true.size else None,
            "felt_force_estimate_error_rms": est_rms,
            "felt_force_estimate_error_rms_pct": _pct(est_rms, t_mean),
            "felt_force_estimate_bias_pct": _pct(est_bias, t_mean)}


def metrics(samples: Mapping[str, FeltSamples],
            truths: Mapping[str, Truth | str]) -> dict[str, Any]:
    """The figures against the truth (module doc), pooled over the thimbles that have one."""
    out: dict[str, Any] = dict.fromkeys(TRUTH_KEYS)
    out["felt_force_truth_per_thimble"] = None
    if not truths:
        out["felt_force_truth"] = NO_TRUTH
        return out
    per: dict[str, Any] = {}
    pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    n_window = n_joined = 0
    missing: list[str] = []
    for name, truth in truths.items():
        if isinstance(truth, str):
            missing.append(f"{name}: {truth}")
            continue
        smp = samples.get(name)
        if smp is None:
            missing.append(f"{name}: no States of it recorded")
            continue
        true = true_force(smp.seq, smp.t_device, truth)
        ok = np.isfinite(true) & np.isfinite(smp.estimate) & np.isfinite(smp.asked)
        n_window += int(smp.seq.size)
        n_joined += int(ok.sum())
        j = (true[ok], np.asarray(smp.estimate, float)[ok], np.asarray(smp.asked, float)[ok])
        pooled.append(j)
        fig = {k.removeprefix("felt_force_"): v for k, v in _figures(*j).items()}
        per[name] = {"samples": int(smp.seq.size), "joined": int(ok.sum()), **fig,
                     "finger_stiffness_n_m": _float(truth.meta.get("finger_stiffness_n_m"))}
    if not pooled:
        out["felt_force_truth"] = "no ground truth: " + "; ".join(missing)
        return out
    out["felt_force_truth_per_thimble"] = per
    out["felt_force_truth_coverage"] = n_joined / n_window if n_window else None
    joined = tuple(np.concatenate(c) for c in zip(*pooled, strict=True))
    if n_joined:
        out.update(_figures(*joined))
    names = ", ".join(per)
    if not n_joined:
        out["felt_force_truth"] = (f"no ground truth: the truth of {names} has no row of the "
                                   f"{n_window} States in the window (another run's file?)")
    else:
        out["felt_force_truth"] = (f"against the emulated fingers' ground truth ({names}: "
                                   f"{n_joined} of {n_window} States joined)")
    if missing:
        out["felt_force_truth"] += "; none for " + "; ".join(missing)
    return out


def _float(text: str | None) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


def _num(v: Any, fmt: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
        else format(v, fmt)


def summary_line(m: Mapping[str, Any]) -> str:
    """One line: the FSR-based felt-force error beside the true one (for the CLIs)."""
    fsr = (f"FSR-based {_num(m.get('felt_force_error_rms'), '.3f')} N rms "
           f"({_num(m.get('felt_force_error_rms_pct'), '.1f')} %), max "
           f"{_num(m.get('felt_force_error_max'), '.3f')} N")
    if m.get("felt_force_true_error_rms") is None:
        true = f"true: {m.get('felt_force_truth') or NO_TRUTH}"
    else:
        true = (f"true {_num(m['felt_force_true_error_rms'], '.3f')} N rms "
                f"({_num(m.get('felt_force_true_error_rms_pct'), '.1f')} %), max "
                f"{_num(m.get('felt_force_true_error_max'), '.3f')} N, bias "
                f"{_num(m.get('felt_force_true_bias'), '+.3f')} N "
                f"({_num(m.get('felt_force_true_bias_pct'), '+.1f')} %); estimate vs true "
                f"{_num(m.get('felt_force_estimate_error_rms'), '.3f')} N rms "
                f"({_num(m.get('felt_force_estimate_error_rms_pct'), '.1f')} %), bias "
                f"{_num(m.get('felt_force_estimate_bias_pct'), '+.1f')} %")
    return f"felt force vs asked (manipulation): {fsr} | {true}"


def truth_metadata(paths: Mapping[str, Path], recording: Path) -> str:
    """The truth files as the recording's metadata (JSON; relative to the recording's folder
    when inside it, so that the folder may move)."""
    base = Path(recording).absolute().parent
    out = {}
    for name, p in paths.items():
        p = Path(p).absolute()
        out[name] = p.relative_to(base).as_posix() if p.is_relative_to(base) else str(p)
    return json.dumps(out)


def recorded_truth_files(recording: Path) -> dict[str, Path] | None:
    """The truth files a recording's metadata names (None: none named: a real device's, or a
    recording made before the truth)."""
    try:
        raw = read_metadata(recording).get("session", {}).get(METADATA_KEY)
        named = json.loads(raw) if raw else None
    except (OSError, ValueError, McapError):  # unreadable or cut short: no truth named
        return None
    if not isinstance(named, dict) or not named:
        return None
    base = Path(recording).absolute().parent
    return {str(k): (base / v if not Path(v).is_absolute() else Path(v))
            for k, v in named.items()}
