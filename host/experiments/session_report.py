"""Metrics and figures of a session, from its recording (live runs and ``replay`` alike).

Everything here reads the dict that ``host.recording.recorder.read_recording`` returns
({channel: [(t, message), ...]}), so a live run and a replay of its MCAP give the same numbers.
Series are taken at the recording rate (``SessionConfig.record_hz``, 200 Hz by default; the
thimbles at their 100 Hz).

Internal force at the robots: ``internal_force_*`` is the mean over the pads of the measured
normal force, f_i = −h_i^m · n̂_i (the paper's f_r,y for N = 2); ``internal_force_sigma_*`` is
σ, the squeeze the backward mapping renders: the load-free internal force the session records
(host.controller.mappings.internal_force_load_free; recordings without it: σ = (1/N)(J_r n̂)ᵀ
h_r^m of (32), which carries part of the load).

The haptic channel (per thimble, at its State rate, pooled over the thimbles):
``felt_force_error_rms`` / ``_max`` [N]: the force the FSR measured against the force the
mapping asked for it (s_h ‖ᵗf‖, the recorded ``force_asked`` of the latest command, before any
clip to the renderable range), over the manipulation window (``…_grasp``: over the grasp);
``felt_force_error_rms_pct``: the rms over the mean asked force [%]; ``…_active``: over the
manipulation window leaving out SAFE/FAULT and the 0.3 s after (the rendering itself, without
the watchdog SAFEs of a stalled host; reported beside, never instead); ``device_safe_s``: time
any thimble spent in SAFE or FAULT while the team held the object (the clutch engaged within
the grasp: when a SAFE thimble drops a rendered force), ``device_safe_s_session`` over the
whole session (e.g. watchdog SAFEs of a stalled host before contact);
``rendering_saturated_s``: time during the grasp a rendering was clipped to a thimble's
force_max (``rendering_clipped_s``) or the closing command was scaled down near σ_max
(``closing_limited_s``); ``felt_internal_force_mean``:
the mean FSR force over s_h, the squeeze the operator is shown, against
``internal_force_sigma_mean``; ``haptic`` says in words whether felt and real force agree,
and ``felt_and_real_part`` is True when they do not. Beside the FSR-based figure, the same
samples against what the emulated fingers really felt (``felt_force_true_error_rms``, ``_max``,
``_rms_pct``, ``felt_force_true_bias``, ``_bias_pct``, the estimate against the truth, ...:
host.experiments.felt_truth), from the emulated thimbles' truth files when the caller names
them (``truth``); a real device has none: ``felt_force_truth`` says so, the figures are None.

Windows (the scripted operator's phases, recorded on /subtask/state):
- manipulation: lift, carry, place (the object is held and moved) — velocity errors, internal
  force mean and std;
- grasp: from the start of close to the end of open — the feedback correlation, as in the
  paper's Fig. 10 which shows the whole grasp (rise, hold, release).
Without phase labels (a real operator) the engaged intervals stand for both windows.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pi_thimble.protocol import Mode

from host.controller.mappings import internal_force
from host.errors import ControllerError
from host.experiments import felt_truth
from host.experiments.latency_report import latency_stages
from host.experiments.metrics import object_dropped
from host.experiments.outcome import clean

MANIPULATION = ("lift", "carry", "place")
GRASP = ("close", "lift", "carry", "place", "open")

# the paper's Sec. IV-B numbers for (iv)
PAPER_IV: dict[str, Any] = {
    "velocity_error_min": [-4.0e-3, -6.7e-3, -5.6e-3],
    "velocity_error_max": [5.3e-3, 10.2e-3, 5.7e-3],
    "internal_force_mean": 12.1,
}


def _arr(msgs: list[tuple[float, dict]], key: str) -> np.ndarray:
    return np.array([np.nan if m.get(key) is None else m[key] for _, m in msgs], dtype=float)


def _nan(x: Any) -> Any:
    if isinstance(x, list):
        return [_nan(v) for v in x]
    return np.nan if x is None else x


def _mode_value(v: Any) -> int:
    """A recorded thimble mode as its number: recordings store the name (``"ACTIVE"``), older
    ones the number."""
    return int(Mode[v]) if isinstance(v, str) else int(v)


def series_topic(topic: str) -> bool:
    """Whether :func:`series` (and so :func:`metrics`) and the haptic path's latency read
    ``topic``: a ``read_recording(where=series_topic)`` decodes only these (about a third of
    a session's bytes)."""
    return topic in ("/subtask/state", "/session/info", "/sim/object") or (
        topic.startswith("/thimble/") and topic.endswith(("/state", "/command")))


def series(rec: dict[str, list[tuple[float, dict]]]) -> dict[str, Any]:
    """Arrays of a recording: control (t, v_c, v_c_d, sigma, squeeze, phase, engaged), object
    (position, pad forces, on support), thimbles (t, force, lost) by name."""
    st = rec.get("/subtask/state", [])
    info = rec.get("/session/info", [(0.0, {})])[0][1]
    out: dict[str, Any] = {"info": info}
    t = np.array([x for x, _ in st])
    out["t"] = t
    out["v_c"] = np.array([_nan(m["v_c"]) for _, m in st], dtype=float).reshape(-1, 6)
    out["v_c_d"] = np.array([_nan(m["v_c_d"]) for _, m in st], dtype=float).reshape(-1, 6)
    out["phase"] = np.array([m.get("phase", "") for _, m in st])
    out["engaged"] = np.array([bool(m.get("engaged")) for _, m in st])
    out["frozen"] = np.array([bool(m.get("frozen")) for _, m in st])
    out["squeeze"] = _arr(st, "squeeze_mean")
    out["closing_scale"] = np.array([float(m.get("closing_scale", 1.0)) for _, m in st])
    n_in = np.asarray(info.get("normals_inward") or [], dtype=float)
    if st and all("sigma" in m for _, m in st[:5]):
        out["sigma"] = _arr(st, "sigma")  # the load-free σ the session rendered
    elif n_in.size and st:
        out["sigma"] = np.array([internal_force(np.asarray(_nan(m["h_r_m"]), float), -n_in)
                                 for _, m in st])
    else:
        out["sigma"] = out["squeeze"].copy()
    ob = rec.get("/sim/object", [])
    if ob:
        out["obj_t"] = np.array([x for x, _ in ob])
        out["obj_p"] = np.array([m["position"] for _, m in ob], dtype=float)
        out["obj_v"] = np.array([_nan(m.get("velocity", [np.nan] * 6)) for _, m in ob],
                                dtype=float)
        out["pad_forces"] = np.array([m.get("pad_forces", []) for _, m in ob], dtype=float)
        out["on_support"] = np.array([bool(m.get("on_support", False)) for _, m in ob])
        out["p_c"] = np.array([m["p_c"] for _, m in st], dtype=float)
    th: dict[str, dict[str, np.ndarray]] = {}
    for ch, msgs in rec.items():
        if ch.startswith("/thimble/") and ch.endswith("/state"):
            name = ch.split("/")[2]
            th[name] = {"t": np.array([x for x, _ in msgs]), "force": _arr(msgs, "force"),
                        "lost": np.array([bool(m.get("feedback_lost")) for _, m in msgs]),
                        "mode": np.array([_mode_value(m.get("mode", 1)) for _, m in msgs]),
                        "force_max": _arr(msgs, "force_max"),
                        "seq": _arr(msgs, "seq"), "t_device": _arr(msgs, "t_device")}
    out["thimbles"] = th
    cmds: dict[str, dict[str, np.ndarray]] = {}
    for ch, msgs in rec.items():
        if ch.startswith("/thimble/") and ch.endswith("/command"):
            name = ch.split("/")[2]
            cmds[name] = {"t": np.array([x for x, _ in msgs]), "d": _arr(msgs, "d"),
                          "asked": _arr(msgs, "force_asked"),
                          "clipped": np.array([bool(m.get("clipped")) for _, m in msgs])}
    out["commands"] = cmds
    return out


def window(s: dict[str, Any], phases: tuple[str, ...]) -> np.ndarray:
    """The samples in the scripted operator's ``phases`` (without phase labels, a real
    operator: the engaged ones)."""
    ph = s["phase"]
    if ph.size and np.any(ph != ""):
        return np.isin(ph, phases)
    return s["engaged"].copy()


def finger_force(s: dict[str, Any], t: np.ndarray) -> np.ndarray:
    """Mean FSR force of the thimbles [N] interpolated at times t (NaN where feedback lost)."""
    cols = []
    for d in s["thimbles"].values():
        if d["t"].size < 2:
            continue
        f = np.where(d["lost"], np.nan, d["force"])
        ok = np.isfinite(f)
        if ok.sum() < 2:
            continue
        cols.append(np.interp(t, d["t"][ok], f[ok], left=np.nan, right=np.nan))
    if not cols:
        return np.full(t.shape, np.nan)
    return np.nanmean(np.array(cols), axis=0)


def _nanmean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.mean(x[np.isfinite(x)])) if np.any(np.isfinite(x)) else math.nan


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return math.nan
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


class MetricsError(ControllerError):
    """A metric that the recording cannot decide (missing or misaligned data): the run is
    not judged as passed."""


def dropped(s: dict[str, Any], *, max_offset: float = 0.03, min_force: float = 0.5,
            max_loss_time: float = 0.05) -> bool:
    """Whether the team lost the object while holding it (host.experiments.metrics rules):
    it fell below the table, slipped > max_offset from the grasp, or a pad lost contact
    while it was off its support.

    Fails closed: raises :class:`MetricsError` when the recording has no object pose, or
    when a control tick of the held window has no object sample at the same session time
    (both are written on every recorded tick; ``/sim/object`` carries the tick's ``t``)."""
    if "obj_p" not in s:
        raise MetricsError("the recording has no /sim/object: whether the object was dropped "
                           "cannot be judged (allowed: a recording of the simulated team)")
    t, obj_t = s["t"], s["obj_t"]
    k = np.searchsorted(obj_t, t)
    kc = np.clip(k, 0, max(obj_t.size - 1, 0))
    has = (k < obj_t.size) & (np.abs(obj_t[kc] - t) <= 1e-9) if obj_t.size else \
        np.zeros(t.shape, bool)
    held = window(s, MANIPULATION) & s["engaged"]
    if np.any(held & ~has):
        raise MetricsError(f"/sim/object has no sample at {int(np.sum(held & ~has))} of the "
                           f"{int(held.sum())} held control ticks (/subtask/state: {t.size} "
                           f"ticks, /sim/object: {obj_t.size} samples): whether the object "
                           "was dropped cannot be judged")
    # the control ticks that have their object sample (the held window has every one)
    obj_k = kc[has]
    obj_p, p_c, held, t = s["obj_p"][obj_k], s["p_c"][has], held[has], t[has]
    if not held.any():
        return bool(np.any(obj_p[:, 2] < 0.2))
    k0 = int(np.argmax(held))
    off = np.linalg.norm((obj_p - obj_p[k0]) - (p_c - p_c[k0]), axis=1)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1e-3
    return bool(object_dropped(held, obj_p[:, 2], off, s["pad_forces"][obj_k],
                               s["on_support"][obj_k], dt, max_offset=max_offset,
                               min_force=min_force, max_loss_time=max_loss_time))


def _hold(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x sampled at t by zero-order hold of (t_src, x) (NaN before the first sample)."""
    if t_src.size == 0:
        return np.full(t.shape, np.nan)
    k = np.searchsorted(t_src, t, side="right") - 1
    out = np.asarray(x, dtype=float)[np.clip(k, 0, None)]
    return np.where(k >= 0, out, np.nan)


def _felt_vs_asked(s: dict[str, Any], d: dict[str, np.ndarray], c: dict[str, np.ndarray],
                   man: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One thimble at its State samples: F* asked (the latest command's), the felt force
    (NaN where the feedback was lost) and whether the sample is in the window ``man``."""
    asked = _hold(c["t"], c["asked"], d["t"])
    felt = np.where(d["lost"], np.nan, d["force"])
    in_man = _hold(s["t"], man.astype(float), d["t"]) > 0.5
    return asked, felt, in_man


def truth_metrics(s: dict[str, Any], man: np.ndarray,
                  truth: Mapping[str, Any] | None) -> dict[str, Any]:
    """The felt force against the emulated fingers' ground truth (host.experiments.
    felt_truth), over the samples of ``felt_force_error_rms``: the manipulation window,
    feedback not lost. ``truth``: each thimble's truth file by name (None: a real device)."""
    samples = {}
    for name, d in s["thimbles"].items():
        c = s["commands"].get(name)
        if d["t"].size == 0 or c is None or c["t"].size == 0:
            continue
        asked, felt, in_man = _felt_vs_asked(s, d, c, man)
        k = in_man & np.isfinite(felt) & np.isfinite(asked)
        samples[name] = felt_truth.FeltSamples(d["seq"][k], d["t_device"][k], felt[k],
                                               asked[k])
    out = felt_truth.metrics(samples, felt_truth.load_truths(truth))
    out["truth_files"] = {k: str(v) for k, v in truth.items()} if truth else None
    return out


def haptic_metrics(s: dict[str, Any], man: np.ndarray, grasp: np.ndarray) -> dict[str, Any]:
    """The haptic channel's metrics (module doc): felt vs asked, SAFE time, saturation."""
    out: dict[str, Any] = {}
    t = s["t"]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    errs: dict[str, list[np.ndarray]] = {"man": [], "grasp": [], "active": []}
    asked_man: list[np.ndarray] = []
    safe = np.zeros(t.shape, bool)
    clipped = np.zeros(t.shape, bool)
    for name, d in s["thimbles"].items():
        c = s["commands"].get(name)
        if d["t"].size == 0:
            continue
        safe |= _hold(d["t"], np.isin(d["mode"], (2, 3)).astype(float), t) > 0.5
        if c is None or c["t"].size == 0:
            continue
        clipped |= _hold(c["t"], (c["clipped"] & (c["asked"] > 0)).astype(float), t) > 0.5
        asked, felt, in_man = _felt_vs_asked(s, d, c, man)
        in_grasp = _hold(t, grasp.astype(float), d["t"]) > 0.5
        e = felt - asked
        errs["man"].append(e[in_man])
        errs["grasp"].append(e[in_grasp])
        # the same, leaving out SAFE/FAULT and the 0.3 s after (a stalled host's watchdog)
        bad = ~np.isin(d["mode"], (1,))
        t_bad = d["t"][bad]
        k = np.searchsorted(t_bad, d["t"], side="right") - 1
        since = np.where(k >= 0, d["t"] - t_bad[np.clip(k, 0, None)], np.inf) \
            if t_bad.size else np.full(d["t"].shape, np.inf)  # never out of ACTIVE
        errs["active"].append(e[in_man & (since > 0.3)])
        asked_man.append(asked[in_man])
    for key, suffix in (("man", ""), ("grasp", "_grasp"), ("active", "_active")):
        e = np.concatenate(errs[key]) if errs[key] else np.array([])
        e = e[np.isfinite(e)]
        out[f"felt_force_error_rms{suffix}"] = float(np.sqrt(np.mean(e**2))) if e.size else \
            math.nan
        out[f"felt_force_error_max{suffix}"] = float(np.max(np.abs(e))) if e.size else math.nan
    a = np.concatenate(asked_man) if asked_man else np.array([])
    a_mean = _nanmean(a)
    out["felt_force_set_point_mean"] = a_mean
    out["felt_force_error_rms_pct"] = (100.0 * out["felt_force_error_rms"] / a_mean
                                       if a_mean and a_mean > 0 else math.nan)
    held = grasp & s["engaged"]  # the team holds the object: what the thimbles render matters
    out["device_safe_s"] = float(np.sum(safe & held) * dt)
    out["device_safe_s_session"] = float(np.sum(safe) * dt)
    governed = s.get("closing_scale", np.ones(t.shape)) < 1.0
    out["rendering_saturated_s"] = float(np.sum((clipped | governed) & grasp) * dt)
    out["rendering_clipped_s"] = float(np.sum(clipped & grasp) * dt)
    out["closing_limited_s"] = float(np.sum(governed & grasp) * dt)
    return out


def haptic_verdict(m: dict[str, Any], s_h: float) -> tuple[bool, str]:
    """Whether felt and real force part, and a sentence saying so."""
    felt = m.get("finger_force_mean", math.nan)
    real = m.get("internal_force_sigma_mean", math.nan)
    shown = felt / s_h if math.isfinite(felt) else math.nan
    m["felt_internal_force_mean"] = shown
    problems = []
    if math.isfinite(shown) and math.isfinite(real) and real > 0 and \
            abs(shown - real) > 0.15 * real:
        problems.append(f"the operator was shown {shown:.1f} N of squeeze while the robots "
                        f"squeezed {real:.1f} N")
    pct = m.get("felt_force_error_rms_pct", math.nan)
    if math.isfinite(pct) and pct > 10.0:
        problems.append(f"the fingertips felt {pct:.0f} % rms off what the mapping asked "
                        f"(worst {m.get('felt_force_error_max', math.nan):.2f} N)")
    if m.get("device_safe_s", 0.0) > 0.0:
        problems.append(f"a thimble was in SAFE for {m['device_safe_s']:.2f} s of the grasp")
    if m.get("rendering_clipped_s", 0.0) > 0.0:
        problems.append(f"the rendering was clipped for {m['rendering_clipped_s']:.2f} s "
                        "(asked beyond what the thimbles can render: saturated)")
    limited = m.get("closing_limited_s", 0.0)
    note = (f"; the closing was held back near what the thimbles can render for {limited:.2f} s"
            if limited > 0.0 else "")
    if not problems:
        return False, (f"felt and real force agree: the operator was shown {shown:.1f} N for "
                       f"{real:.1f} N at the robots, felt error "
                       f"{m.get('felt_force_error_rms', math.nan):.3f} N rms "
                       f"({pct:.1f} % of the set point){note}")
    return True, "FELT AND REAL FORCE PART: " + "; ".join(problems)


def metrics(s: dict[str, Any], truth: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The (iv) metrics (see the module docstring for the windows); ``truth``: the emulated
    thimbles' truth files by name, for the figures against the truth (None: a real device,
    the figures are None)."""
    man = window(s, MANIPULATION)
    grasp = window(s, GRASP)
    out: dict[str, Any] = {}
    e = s["v_c"][:, :3] - s["v_c_d"][:, :3]
    if man.any():
        em = e[man]
        out["velocity_error_min"] = np.nanmin(em, axis=0).tolist()
        out["velocity_error_max"] = np.nanmax(em, axis=0).tolist()
        out["velocity_error_rms"] = np.sqrt(np.nanmean(em**2, axis=0)).tolist()
        out["velocity_error_mean"] = np.nanmean(em, axis=0).tolist()
        out["internal_force_mean"] = float(np.nanmean(s["squeeze"][man]))
        out["internal_force_std"] = float(np.nanstd(s["squeeze"][man]))
        out["internal_force_sigma_mean"] = float(np.nanmean(s["sigma"][man]))
        out["internal_force_sigma_std"] = float(np.nanstd(s["sigma"][man]))
        out["manipulation_s"] = float(man.sum() * np.median(np.diff(s["t"])))
        ff = finger_force(s, s["t"])
        out["finger_force_mean"] = _nanmean(ff[man])
        out["desired_speed_peak"] = float(np.nanmax(np.linalg.norm(s["v_c_d"][man, :3],
                                                                    axis=1)))
    else:
        for k in ("velocity_error_min", "velocity_error_max", "velocity_error_rms",
                  "velocity_error_mean"):
            out[k] = [math.nan] * 3
        out["internal_force_mean"] = out["internal_force_std"] = math.nan
    if e.shape[0]:
        out["velocity_error_min_all"] = np.nanmin(e, axis=0).tolist()  # the whole session
        out["velocity_error_max_all"] = np.nanmax(e, axis=0).tolist()
    ff = finger_force(s, s["t"])
    out["feedback_correlation"] = pearson(s["squeeze"][grasp], ff[grasp])
    out["feedback_correlation_sigma"] = pearson(s["sigma"][grasp], ff[grasp])
    out["feedback_correlation_manipulation"] = pearson(s["squeeze"][man], ff[man])
    out["feedback_correlation_sigma_manipulation"] = pearson(s["sigma"][man], ff[man])
    out.update(haptic_metrics(s, man, grasp))
    out.update(truth_metrics(s, man, truth))
    s_h = float(s["info"].get("config", {}).get("s_h", 4.7 / 30.0))
    out["felt_and_real_part"], out["haptic"] = haptic_verdict(out, s_h)
    # None (not judged: no object recorded, e.g. a real team) is never a pass: goal_check's
    # no_drop is True only for False
    out["object_dropped"] = dropped(s) if "obj_p" in s else None
    disp = s["info"].get("planned_displacement")
    if "obj_p" in s and disp is not None and s["obj_p"].shape[0]:
        actual = s["obj_p"][-1] - s["obj_p"][0]
        out["place_error"] = float(np.linalg.norm(actual - np.asarray(disp, float)))
        out["object_displacement"] = actual.tolist()
        out["planned_displacement"] = list(disp)
    else:
        out["place_error"] = math.nan
    lost = {n: bool(d["lost"].any()) for n, d in s["thimbles"].items()}
    out["feedback_lost"] = lost
    out["operator_frozen_s"] = float(s["frozen"].sum() * np.median(np.diff(s["t"]))) \
        if s["t"].size > 1 else 0.0
    return out


def goal_check(m: dict[str, Any]) -> dict[str, bool]:
    """The goals of experiment (iv) (docs/session.md)."""
    lo, hi = PAPER_IV["velocity_error_min"], PAPER_IV["velocity_error_max"]
    vmin, vmax = m["velocity_error_min"], m["velocity_error_max"]
    return {
        "velocity_errors_within_paper": bool(all(lo[k] <= vmin[k] and vmax[k] <= hi[k]
                                                 for k in range(3))),
        "internal_force_mean_12N_10pct": bool(abs(m["internal_force_mean"] - 12.0) <= 1.2),
        "internal_force_std_le_1.5N": bool(m["internal_force_std"] <= 1.5),
        "feedback_correlation_ge_0.9": bool(m["feedback_correlation"] >= 0.9),
        "no_drop": m["object_dropped"] is False,
        "place_error_le_1cm": bool(m["place_error"] <= 0.01),
        "felt_force_error_rms_le_10pct": bool(m.get("felt_force_error_rms_pct", math.nan)
                                              <= 10.0),
        "device_safe_s_eq_0": bool(m.get("device_safe_s", 0.0) == 0.0),
    }


# ------------------------------------------------------------------------------ figures


def _pyplot() -> Any:
    """matplotlib's pyplot on the Agg back end, imported only when a figure is drawn (about
    1 s: a session run without figures, or the metrics alone, never pays it)."""
    import matplotlib  # deferred: ≈ 1 s to import, for the figures only

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: as above

    return plt


def figure_velocity(s: dict[str, Any], path: Path, title: str = "") -> Path:
    """Fig. 9: cooperative velocity desired (blue) vs actual (green), x, y, z, and the error."""
    t, vd, va = s["t"], s["v_c_d"], s["v_c"]
    fig, ax = _pyplot().subplots(2, 3, figsize=(13, 6), sharex=True)
    for k, name in enumerate("xyz"):
        ax[0, k].plot(t, vd[:, k], color="tab:blue", lw=1.2, label="desired")
        ax[0, k].plot(t, va[:, k], color="tab:green", lw=1.0, ls="--", label="actual")
        ax[0, k].set_ylabel(f"v_c,{name} [m/s]")
        ax[0, k].grid(alpha=0.3)
        ax[0, k].legend(loc="best", fontsize=8)
        ax[1, k].plot(t, va[:, k] - vd[:, k], color="tab:red", lw=0.8)
        ax[1, k].axhline(PAPER_IV["velocity_error_min"][k], color="0.5", ls=":", lw=0.8)
        ax[1, k].axhline(PAPER_IV["velocity_error_max"][k], color="0.5", ls=":", lw=0.8)
        ax[1, k].set_ylabel(f"error v_c,{name} [m/s]")
        ax[1, k].set_xlabel("time [s]")
        ax[1, k].grid(alpha=0.3)
    fig.suptitle(title or "Experiment (iv): cooperative velocity (dotted: the paper's interval)")
    return _save(fig, path)


def figure_force(s: dict[str, Any], path: Path, title: str = "") -> Path:
    """Fig. 10: internal force at the robots vs the finger force measured by the FSRs."""
    t = s["t"]
    fig, ax1 = _pyplot().subplots(figsize=(10, 4.5))
    ax1.plot(t, s["squeeze"], color="tab:blue", lw=1.0,
             label="internal force at the robots (mean pad squeeze)")
    ax1.plot(t, s["sigma"], color="tab:cyan", lw=0.8, ls=":", label="σ (rendered)")
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("internal force [N]")
    ax1.grid(alpha=0.3)
    ax2 = ax1.twinx()
    colors = ("tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for k, (name, d) in enumerate(s["thimbles"].items()):
        ax2.plot(d["t"], d["force"], lw=1.0, color=colors[k % len(colors)],
                 label=f"FSR force, {name}")
    ax2.set_ylabel("finger force (FSR) [N]")
    # scale the right axis by s_h so that equal heights mean equal rendered force
    s_h = float(s["info"].get("config", {}).get("s_h", 4.7 / 30.0))
    lo, hi = ax1.get_ylim()
    ax2.set_ylim(lo * s_h, hi * s_h)
    h1, l1 = ax1.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax1.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    fig.suptitle(title or "Experiment (iv): internal force vs fingertip feedback "
                 f"(right axis = left × s_h = {s_h:.3f})")
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def report(rec: dict[str, list[tuple[float, dict]]], out_dir: Path, stem: str,
           title: str = "", truth: Mapping[str, Any] | None = None,
           figures: bool = True) -> dict[str, Any]:
    """Figures (PNG) and metrics (JSON) of a recording into out_dir; returns the metrics.
    ``truth``: the emulated thimbles' truth files by name (None: none, a real device);
    ``figures``: False draws none (the metrics' ``figures`` is then empty)."""
    s = series(rec)
    m = metrics(s, truth)
    m["goals"] = goal_check(m) if "velocity_error_min" in m else {}

    m["latency"] = latency_stages(rec)  # per stage of the haptic path, per thimble
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m["figures"] = []
    if figures:
        fv = figure_velocity(s, out / f"{stem}_velocity.png", title and f"{title}: velocity")
        ff = figure_force(s, out / f"{stem}_force.png", title and f"{title}: internal force")
        m["figures"] = [str(fv), str(ff)]
    (out / f"{stem}.json").write_text(json.dumps(clean(m), indent=2) + "\n")
    return m
