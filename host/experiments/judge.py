"""Judging one recorded run of experiments (i)–(iii): the paper's metrics on its window and
on the whole run after the grasp, the grasp's health, the goals and the list of failures.
Pure: the recorded series in, JSON-ready numbers out."""

from __future__ import annotations

import math

import numpy as np

from host.experiments import metrics
from host.experiments.config import (
    F_II,
    GOALS,
    IMPACT_WINDOW,
    PAD_LOSS_MIN_S,
    PAD_MIN_FORCE,
    PAD_SHARE_MIN,
    PHASE_WINDOW,
    SQUEEZE_TOL,
    TARGET_TOL_M,
    TARGET_TOL_RAD,
    WINDOWS,
    ExperimentConfig,
)


def measure(cfg: ExperimentConfig, s: dict[str, np.ndarray], dt: float) -> dict:
    """The paper's metrics on its window, the same on the whole run after the grasp
    (``*_whole_run``), and the grasp's health (drop, pads' contact, slip)."""
    held = s["held"].astype(bool)
    ph = s["phase"]
    win = ph == PHASE_WINDOW
    whole = held  # every sample after the grasp was made
    on_sup = s["on_support"].astype(bool)
    dropped = metrics.object_dropped(held, s["obj_z"], s["obj_offset"], s["pad_force"], on_sup,
                                     dt, min_force=PAD_MIN_FORCE)
    # (iii): the impact window after the latch (judged as the impact, not as the hold)
    t_latch = float(s["t"][win][0]) if np.any(win) else np.inf
    bounce = win & (s["t"] <= t_latch + IMPACT_WINDOW)
    res: dict = {"paper_window": WINDOWS[cfg.name],
                 "paper_window_s": float(np.count_nonzero(win) * dt),
                 "whole_run_s": float(np.count_nonzero(whole | (ph <= 0)) * dt)}
    if cfg.name == "i":
        e = s["v_c"][:, :3] - s["v_c_d"][:, :3]
        res.update(metrics.experiment_i(s["t"][win], e[win], s["e_vr"][win],
                                        cfg.measured_duration))
        w = metrics.experiment_i(s["t"][whole], e[whole], s["e_vr"][whole], cfg.measured_duration)
        for k in ("velocity_error_mean", "velocity_error_rms", "velocity_error_peak",
                  "relative_velocity_error_rms"):
            res[f"{k}_whole_run"] = w[k]
        eo = s["v_obj"][:, :3] - s["v_c_d"][:, :3]
        res["object_velocity_error_rms"] = metrics.rms(eo[win]).tolist()
        res["object_velocity_error_rms_whole_run"] = metrics.rms(eo[whole]).tolist()
    elif cfg.name == "ii":
        e = s["v_c"][:, 5] - s["v_c_d"][:, 5]
        res.update(metrics.experiment_ii(e[win], s["e_vr"][win]))
        w = metrics.experiment_ii(e[whole], s["e_vr"][whole])
        for k in w:
            res[f"{k}_whole_run"] = w[k]
        first = win & (s["t"] <= 1.0 / F_II + 1e-9)
        res["angular_velocity_error_mean_first_period"] = float(np.mean(e[first]))
        eo = (s["v_obj"][:, 5] - s["v_c_d"][:, 5])[:, None]
        res["object_angular_velocity_error_rms"] = float(metrics.rms(eo[win])[0])
        res["object_angular_velocity_error_rms_whole_run"] = float(metrics.rms(eo[whole])[0])
    else:
        e = s["v_r"] - s["v_r_d"]  # (T, N−1) along the pair lines
        impact = (ph == 0) | bounce
        res.update(metrics.experiment_iii(e[ph < 0], s["v_r_d"][ph < 0], e[impact],
                                          e[win], s["squeeze"][win]))
        res["pad_force_mean"] = float(np.mean(s["pad_force"][win]))
        # the whole run: approach, impact and manipulation without the impact window cut out
        res["relative_velocity_error_peak_whole_run"] = float(np.max(np.abs(e)))
        res["manipulation_error_mean_whole_run"] = float(np.mean(np.abs(e[ph >= 0])))
    res["joint_limit_margin_min_rad"] = float(np.min(s["margin"]))
    res["object_dropped"] = bool(dropped)
    res["max_object_slip_m"] = float(np.max(s["obj_offset"][held])) if np.any(held) else 0.0
    # The pads while the object is held off its support: per pad, the mean normal force and
    # the time below PAD_MIN_FORCE, counted as lost only for a stretch of at least
    # PAD_LOSS_MIN_S (shorter dips are chatter: pad_contact_chatter_s, reported, not judged).
    # (iii) latches its grasp at the impact and the pads bounce for the impact window after
    # it: reported apart as pad_contact_lost_impact_s, not judged.
    air = held & ~on_sup
    pf = s["pad_force"]
    low = pf < PAD_MIN_FORCE  # (T, N)
    if cfg.name == "iii":
        res["pad_contact_lost_impact_s"] = float(
            np.count_nonzero(np.any(low, axis=1) & air & bounce) * dt)
        air = air & ~bounce
    n_min = max(1, int(round(PAD_LOSS_MIN_S / dt)))
    lost = metrics.long_runs(low & air[:, None], n_min)
    if np.any(air):
        res["pad_force_mean_per_pad"] = np.mean(pf[air], axis=0).tolist()
        res["pad_force_min_held"] = float(np.min(pf[air]))
        res["pad_contact_lost_s"] = float(np.count_nonzero(np.any(lost, axis=1)) * dt)
        res["pad_contact_chatter_s"] = float(np.count_nonzero(
            np.any(low & air[:, None] & ~lost, axis=1)) * dt)
    else:
        res["pad_force_mean_per_pad"] = [math.nan] * pf.shape[1]
        res["pad_force_min_held"] = math.nan
        res["pad_contact_lost_s"] = 0.0
        res["pad_contact_chatter_s"] = 0.0
    return res


def failures(name: str, res: dict) -> list[str]:
    """Everything that went wrong in a run, one sentence each (empty: nothing did)."""
    out = []
    if res.get("object_dropped"):
        out.append("the object was dropped")
    if res.get("pad_contact_lost_s", 0.0) > 0.0:
        out.append(f"a pad lost contact while holding the object off the table for "
                   f"{res['pad_contact_lost_s']:.3f} s (normal force < {PAD_MIN_FORCE} N for "
                   f"≥ {PAD_LOSS_MIN_S} s at a stretch; "
                   f"smallest {res['pad_force_min_held']:.2f} N)")
    if res.get("contact_detected_on_touch") is False:
        out.append("contact was detected before any pad touched the object (sensor noise)")
    per = res.get("pad_force_mean_per_pad")
    f_set = res.get("squeeze_set_n")
    if per and f_set and all(math.isfinite(x) for x in per):
        mean = float(np.mean(per))
        if abs(mean - f_set) > SQUEEZE_TOL * f_set:
            out.append(f"squeeze off: the pads' mean normal force is {mean:.1f} N, set "
                       f"{f_set:.1f} N (allowed ±{100 * SQUEEZE_TOL:.0f} %)")
        if min(per) < PAD_SHARE_MIN * mean:
            out.append(f"uneven grasp: the smallest pad's mean normal force {min(per):.1f} N "
                       f"is below {PAD_SHARE_MIN:.2f} of the mean {mean:.1f} N")
    if not res.get("target_reached", False):
        out.append(f"target missed: the object ended {res.get('target_error_m', math.nan):.3f} m"
                   f" / {res.get('target_error_rad', math.nan):.3f} rad from where it was sent "
                   f"(allowed {TARGET_TOL_M} m / {TARGET_TOL_RAD} rad)")
    for k, ok in goal_check(name, res).items():
        if not ok and k not in ("no_drop", "target_reached"):
            yz = isinstance(res.get(k), list)
            out.append(f"goal {k} missed: {res.get(k)} (bound {GOALS[name][k]})"
                       if not yz else f"goal {k} missed: {[f'{x:.3g}' for x in res[k]]} "
                       f"(bound {GOALS[name][k]})")
    return out


def figure_series(cfg: ExperimentConfig, s: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    win = s["phase"] == PHASE_WINDOW
    if cfg.name == "i":
        return {"t": s["t"], "v_c": s["v_c"][:, :3], "v_c_d": s["v_c_d"][:, :3], "window": win}
    if cfg.name == "ii":
        return {"t": s["t"], "w_c": s["v_c"][:, 5], "w_c_d": s["v_c_d"][:, 5], "window": win}
    return {"t": s["t"], "v_r": s["v_r"][:, 0], "v_r_d": s["v_r_d"][:, 0],
            "phase": s["phase"], "squeeze": s["squeeze"]}


def goal_check(name: str, res: dict) -> dict[str, bool]:
    """Which of the goals (:data:`GOALS`) a result meets (name → met)."""
    out = {}
    for key, bound in GOALS[name].items():
        val = res[key]
        if isinstance(bound, list):
            out[key] = all(b is None or abs(v) <= b for v, b in zip(val, bound, strict=True))
        else:
            out[key] = abs(val) <= bound
    out["no_drop"] = not res["object_dropped"]
    out["target_reached"] = bool(res.get("target_reached", False))
    return out
