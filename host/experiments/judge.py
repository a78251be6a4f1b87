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
    OBJECT_GOALS,
    PAD_LOSS_MIN_S,
    PAD_MIN_FORCE,
    PAD_SHARE_MIN,
    PHASE_WINDOW,
    SLIP_MAX_M,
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
    slip_v = s.get("pad_slip_v")  # (T, N, 3) sliding velocity of each pad over the object
    slip = (np.linalg.norm(slip_v, axis=2) if slip_v is not None
            else np.zeros_like(s["pad_force"]))
    dropped = metrics.object_dropped(held, s["obj_z"], s["obj_offset"], s["pad_force"], on_sup,
                                     dt, min_force=PAD_MIN_FORCE, pad_slip=slip,
                                     max_slip=SLIP_MAX_M)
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
        eo = s["v_obj"][:, :3] - s["v_c_d"][:, :3]  # the object's true velocity
        mo = metrics.experiment_i(s["t"][win], eo[win], s["e_vr"][win], cfg.measured_duration)
        for k in ("velocity_error_mean", "velocity_error_rms", "velocity_error_peak",
                  "velocity_error_peak_start", "velocity_error_peak_end"):
            res[f"object_{k}"] = mo[k]
        res["object_velocity_error_peak_whole_run"] = metrics.peak(eo[whole]).tolist()
        res["object_velocity_error_rms_whole_run"] = metrics.rms(eo[whole]).tolist()
    elif cfg.name == "ii":
        e = s["v_c"][:, 5] - s["v_c_d"][:, 5]
        res.update(metrics.experiment_ii(e[win], s["e_vr"][win]))
        w = metrics.experiment_ii(e[whole], s["e_vr"][whole])
        for k in w:
            res[f"{k}_whole_run"] = w[k]
        first = win & (s["t"] <= 1.0 / F_II + 1e-9)
        res["angular_velocity_error_mean_first_period"] = float(np.mean(e[first]))
        eo = s["v_obj"][:, 5] - s["v_c_d"][:, 5]  # the object's true angular velocity
        mo = metrics.experiment_ii(eo[win], s["e_vr"][win])
        for k in ("angular_velocity_error_mean", "angular_velocity_error_rms",
                  "angular_velocity_error_peak"):
            res[f"object_{k}"] = mo[k]
        res["object_angular_velocity_error_mean_first_period"] = float(np.mean(eo[first]))
        res["object_angular_velocity_error_peak_whole_run"] = float(np.max(np.abs(eo[whole])))
        res["object_angular_velocity_error_rms_whole_run"] = float(
            metrics.rms(eo[whole][:, None])[0])
    else:
        e = s["v_r"] - s["v_r_d"]  # (T, N−1) along the pair lines
        impact = (ph == 0) | bounce
        res.update(metrics.experiment_iii(e[ph < 0], s["v_r_d"][ph < 0], e[impact],
                                          e[win], s["squeeze"][win]))
        res["pad_force_mean"] = float(np.mean(s["pad_force"][win]))
        # the whole run: approach, impact and manipulation without the impact window cut out
        res["relative_velocity_error_peak_whole_run"] = float(np.max(np.abs(e)))
        res["manipulation_error_mean_whole_run"] = float(np.mean(np.abs(e[ph >= 0])))
        # the truth: each pad's velocity relative to the object at their contact, slide and
        # normal rate (what the relative subtask holds at zero, seen from the object)
        rel = np.sqrt(slip**2 + s.get("pad_normal_rate", np.zeros_like(slip))**2)  # (T, N)
        res["object_manipulation_error_mean"] = float(np.mean(rel[win]))
        res["object_manipulation_error_peak"] = float(np.max(rel[win]))
    res["joint_limit_margin_min_rad"] = float(np.min(s["margin"]))
    res["object_dropped"] = bool(dropped)
    res["max_object_slip_m"] = float(np.max(s["obj_offset"][held])) if np.any(held) else 0.0
    res.update(_grasp_contact(cfg, s, slip, held, on_sup, bounce, dt))
    return res


def _grasp_contact(cfg: ExperimentConfig, s: dict[str, np.ndarray], slip: np.ndarray,
                   held: np.ndarray, on_sup: np.ndarray, bounce: np.ndarray, dt: float) -> dict:
    """The pads' contact and slip while the object is held.

    - Below two pads: fewer than two pads at PAD_MIN_FORCE or more while the object is off its
      support, any moment (``pads_below_two_s``, judged with no grace time).
    - A single pad below PAD_MIN_FORCE while at least two others press (N ≥ 3): lost contact
      for a stretch of at least PAD_LOSS_MIN_S (``pad_contact_lost_s``, judged); shorter dips
      are chatter (``pad_contact_chatter_s``, reported). (iii) latches its grasp at the impact
      and the pads bounce for the impact window after it: a single pad's dips there are
      reported apart as ``pad_contact_lost_impact_s``.
    - Slip: how far each pad slid over the object while held (``slip_path_max_m``, judged
      against SLIP_MAX_M as part of the drop rule), its net displacement, and the slip during
      every dip above (``dip_slip_path_max_m``: the largest path a pad slid within one dip;
      ``dip_slip_speed_max``) against the sliding speed outside them.
    """
    res: dict = {}
    air = held & ~on_sup
    pf = s["pad_force"]
    low = pf < PAD_MIN_FORCE  # (T, N)
    below2 = metrics.below_two_pads(held, on_sup, pf, PAD_MIN_FORCE)
    two_dips = metrics.runs(below2)
    res["pads_below_two_s"] = float(np.count_nonzero(below2) * dt)
    res["pads_below_two_dips"] = len(two_dips)
    res["pads_below_two_longest_s"] = max((b - a for a, b in two_dips), default=0) * dt
    one = air & ~below2  # at least two pads press: a single pad's dip is judged by its length
    if cfg.name == "iii":
        res["pad_contact_lost_impact_s"] = float(
            np.count_nonzero(np.any(low, axis=1) & one & bounce) * dt)
        one = one & ~bounce
    n_min = max(1, int(round(PAD_LOSS_MIN_S / dt)))
    lost = metrics.long_runs(low & one[:, None], n_min)
    chatter = np.any(low & one[:, None] & ~lost, axis=1)
    if np.any(air):
        res["pad_force_mean_per_pad"] = np.mean(pf[air], axis=0).tolist()
        res["pad_force_min_held"] = float(np.min(pf[air]))
        res["pad_contact_lost_s"] = float(np.count_nonzero(np.any(lost, axis=1)) * dt)
        res["pad_contact_chatter_s"] = float(np.count_nonzero(chatter) * dt)
    else:
        res["pad_force_mean_per_pad"] = [math.nan] * pf.shape[1]
        res["pad_force_min_held"] = math.nan
        res["pad_contact_lost_s"] = 0.0
        res["pad_contact_chatter_s"] = 0.0
    path = metrics.slip_distance(slip, held, dt)
    res["slip_path_per_pad_m"] = path.tolist()
    res["slip_path_max_m"] = float(np.max(path)) if path.size else 0.0
    slip_v = s.get("pad_slip_v")
    net = (np.linalg.norm(np.sum(slip_v[held], axis=0), axis=1) * dt if slip_v is not None
           else np.zeros(pf.shape[1]))
    res["slip_net_max_m"] = float(np.max(net)) if net.size else 0.0
    dips = metrics.runs(below2 | chatter | np.any(lost, axis=1))
    res["dip_slip_path_max_m"], res["dip_slip_speed_max"] = metrics.dip_slip(slip, dips, dt)
    in_dip = np.zeros(held.shape, dtype=bool)
    for a, b in dips:
        in_dip[a:b] = True
    calm = air & ~in_dip
    res["slip_speed_max_outside_dips"] = float(np.max(slip[calm])) if np.any(calm) else 0.0
    return res


def failures(name: str, res: dict) -> list[str]:
    """Everything that went wrong in a run, one sentence each (empty: nothing did)."""
    out = []
    if res.get("object_dropped"):
        out.append("the object was dropped")
    if res.get("pads_below_two_s", 0.0) > 0.0:
        out.append(f"fewer than two pads pressed on the object while it was off the table for "
                   f"{res['pads_below_two_s']:.3f} s in all ({res['pads_below_two_dips']} "
                   f"dips, longest {res['pads_below_two_longest_s']:.3f} s; normal force "
                   f"< {PAD_MIN_FORCE} N, no grace time; the object slid up to "
                   f"{1e6 * res.get('dip_slip_path_max_m', 0.0):.0f} µm over a pad in one dip)")
    if res.get("slip_path_max_m", 0.0) > SLIP_MAX_M:
        out.append(f"the object slipped: a pad slid {1e3 * res['slip_path_max_m']:.2f} mm over "
                   f"it while it was held (allowed {1e3 * SLIP_MAX_M:.1f} mm)")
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
    bounds = {**GOALS[name], **OBJECT_GOALS[name]}
    for k, ok in goal_check(name, res).items():
        if not ok and k not in ("no_drop", "target_reached"):
            yz = isinstance(res.get(k), list)
            out.append(f"goal {k} missed: {res.get(k)} (bound {bounds[k]})"
                       if not yz else f"goal {k} missed: {[f'{x:.3g}' for x in res[k]]} "
                       f"(bound {bounds[k]})")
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
    """Which of the goals (:data:`GOALS`, and :data:`OBJECT_GOALS` on the object's true motion
    when the result has them) a result meets (name → met)."""
    out = {}
    goals = dict(GOALS[name])
    goals.update({k: b for k, b in OBJECT_GOALS[name].items() if k in res})
    for key, bound in goals.items():
        val = res[key]
        if isinstance(bound, list):
            out[key] = all(b is None or abs(v) <= b for v, b in zip(val, bound, strict=True))
        else:
            out[key] = abs(val) <= bound
    out["no_drop"] = not res["object_dropped"]
    out["target_reached"] = bool(res.get("target_reached", False))
    return out
