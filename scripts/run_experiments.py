#!/usr/bin/env python3
"""Regenerate docs/experiments.md and docs/figures/: the paper's experiments (i)–(iii) on the
simulated LWR team for N = 2, 3, 4, 6, 8, the spread over seeds, and the robustness ranges.

    .venv/bin/python scripts/run_experiments.py [--robots 2,3,4,6,8] [--seeds 0-9]
        [--seed-robots 2,3,4,6,8] [--no-robustness] [--out docs] [--markdown-only]
        [--parts matrix,spread,heavy,robustness,two-kg,creep] [--variant TEXT ...]

Every run is cached as JSON under out/experiments_cache/ (keyed by its configuration), so an
interrupted regeneration resumes, and ``--markdown-only`` rewrites the markdown from the cache
(runs not in it are listed as not run). Runs are sequential (one core). Exit code 1 when any
seed-0 run of the matrix failed (drop, lost contact, target missed, goal missed), as
``thimble-host experiment ... --check`` does.

A time-limited regeneration runs subsets, one invocation each, in the order it wants them
cached, then writes the markdown from the cache with ``--markdown-only`` and the defaults.
Every invocation writes the markdown and the summary figures from what it ran and what the
cache holds; whatever neither holds is listed as not run:

- ``--parts`` selects what is run: ``matrix`` (seed 0 per N of ``--robots``, with the figures),
  ``spread`` (``--seeds`` at ``--seed-robots``), ``heavy`` (the heavy objects of (iii)),
  ``robustness`` (the variants), ``two-kg`` (2 kg at N = 2 over ``--seeds``), ``creep`` (the
  creep figure's four runs); default all. ``--no-robustness`` drops heavy, robustness, two-kg
  and creep.
- ``--variant TEXT`` (repeatable) runs only the robustness variants whose "group: label"
  contains one of the texts (e.g. ``--variant "joint friction: 0.05 N m, N ="``); the others
  are taken from the cache.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from host.experiments.config import (  # noqa: E402
    FT_NOISE,
    GOALS,
    MARGIN,
    OBJECT_GOALS,
    PAD_LOSS_MIN_S,
    PAD_MIN_FORCE,
    PAD_SHARE_MIN,
    PAPER,
    SLIP_MAX_M,
    SQUEEZE_TOL,
    TARGET_TOL_M,
    TARGET_TOL_RAD,
    WINDOWS,
    ExperimentConfig,
)
from host.experiments.runner import run_experiment  # noqa: E402
from sim.team.lwr import ArmParams  # noqa: E402

NAMES = ("i", "ii", "iii")
#: What a regeneration runs (``--parts``), in the order it runs them.
PARTS = ("matrix", "spread", "heavy", "robustness", "two-kg", "creep")
HEAVY_MASSES = {2: (1.0, 2.0, 4.0, 6.0), 4: (2.0, 4.0, 6.0)}  # [kg] per N, (iii)
CACHE = ROOT / "out" / "experiments_cache"
#: Figures of the runs before the ground-truth changes (the contact model, the controller
#: additions, the procedure), judged by today's judge: measured once, kept as data (that code
#: is gone), compared with today's runs in "Before and after".
BEFORE = ROOT / "docs" / "figures" / "before.json"
#: The scene's contact model before the changes (for the creep figure, on today's controller).
OLD_CONTACT = (("pad_friction_timeconst", None), ("noslip_iterations", 0))
TITLES = {"i": "(i) cooperative translation", "ii": "(ii) cooperative rotation about z",
          "iii": "(iii) relative approach and hold"}

#: (key, label, [y,z] for 3-vectors) shown per experiment: the paper's window, then the whole
#: run after the grasp.
ROWS = {
    "i": [("velocity_error_mean", "mean error (y, z) [m/s]", True),
          ("object_velocity_error_mean", "object (truth): mean error (y, z) [m/s]", True),
          ("velocity_error_rms", "RMS error (y, z) [m/s]", True),
          ("velocity_error_peak", "peak abs. error (y, z) [m/s]", True),
          ("object_velocity_error_peak", "object (truth): peak abs. error (y, z) [m/s]", True),
          ("velocity_error_peak_start", "spike in the first second (y, z) [m/s]", True),
          ("velocity_error_peak_end", "spike in the last second (y, z) [m/s]", True),
          ("velocity_error_mean_whole_run", "whole run: mean error (y, z) [m/s]", True),
          ("velocity_error_peak_whole_run", "whole run: peak abs. error (y, z) [m/s]", True),
          ("object_velocity_error_peak_whole_run",
           "object (truth), whole run: peak abs. error (y, z) [m/s]", True)],
    "ii": [("angular_velocity_error_mean", "mean error ω_z [rad/s]", False),
           ("object_angular_velocity_error_mean", "object (truth): mean error ω_z [rad/s]",
            False),
           ("angular_velocity_error_mean_first_period", "mean error ω_z, first 6 s [rad/s]",
            False),
           ("angular_velocity_error_rms", "RMS error ω_z [rad/s]", False),
           ("angular_velocity_error_peak", "peak abs. error ω_z [rad/s]", False),
           ("object_angular_velocity_error_peak", "object (truth): peak abs. error ω_z [rad/s]",
            False),
           ("angular_velocity_error_mean_whole_run", "whole run: mean error ω_z [rad/s]",
            False),
           ("angular_velocity_error_peak_whole_run", "whole run: peak abs. error ω_z [rad/s]",
            False),
           ("object_angular_velocity_error_peak_whole_run",
            "object (truth), whole run: peak abs. error ω_z [rad/s]", False)],
    "iii": [("approach_overshoot", "approach overshoot [m/s]", False),
            ("impact_error_peak", "impact peak abs. error [m/s]", False),
            ("manipulation_error_mean", "manipulation mean abs. error [m/s]", False),
            ("object_manipulation_error_mean",
             "object (truth): pads' mean abs. velocity over the object [m/s]", False),
            ("manipulation_error_peak", "manipulation peak abs. error [m/s]", False),
            ("internal_force_mean", "measured squeeze while manipulating, mean [N]", False),
            ("relative_velocity_error_peak_whole_run",
             "whole run: peak abs. relative error (approach step included) [m/s]", False),
            ("manipulation_error_mean_whole_run",
             "whole run: mean abs. relative error from the first contact on [m/s]", False),
            ("pad_contact_lost_impact_s",
             f"pad below {PAD_MIN_FORCE} N in the impact window, off the table (not judged) "
             "[s]", False)],
}
COMMON_ROWS = [("target_error_m", "target: object vs set point at the end [m]", False),
               ("target_error_rad", "target: object vs set point at the end [rad]", False),
               ("pad_force_min_held", "smallest pad normal force while held [N]", False),
               ("pads_below_two_s", f"fewer than two pads ≥ {PAD_MIN_FORCE} N off the table, "
                "any moment (no grace time) [s]", False),
               ("pad_contact_lost_s", f"one pad below {PAD_MIN_FORCE} N while ≥ 2 press, "
                f"≥ {1000 * PAD_LOSS_MIN_S:.0f} ms at a stretch [s]", False),
               ("pad_contact_chatter_s", f"one pad below {PAD_MIN_FORCE} N while ≥ 2 press, "
                f"< {1000 * PAD_LOSS_MIN_S:.0f} ms (chatter, not judged) [s]", False),
               ("dip_slip_path_max_m", "slip over a pad within one dip, max [m]", False),
               ("slip_path_max_m", "slip: path a pad slid over the object while held, max [m]",
                False),
               ("slip_net_max_m", "slip: net displacement of the object over a pad, max [m]",
                False),
               ("max_object_slip_m", "object vs the grasp frame (controller's estimate), max "
                "[m]", False),
               ("object_dropped", "object dropped", False)]
#: The metric whose spread over seeds is tabulated (and the goal it is judged by).
SPREAD = {"i": [("velocity_error_mean", 1), ("velocity_error_mean", 2),
                ("object_velocity_error_mean", 1), ("object_velocity_error_mean", 2),
                ("velocity_error_peak", 1), ("velocity_error_peak", 2),
                ("object_velocity_error_peak", 1), ("object_velocity_error_peak", 2),
                ("velocity_error_peak_whole_run", 1), ("velocity_error_peak_whole_run", 2)],
          "ii": [("angular_velocity_error_mean", None),
                 ("object_angular_velocity_error_mean", None),
                 ("angular_velocity_error_peak", None),
                 ("object_angular_velocity_error_peak", None),
                 ("angular_velocity_error_peak_whole_run", None)],
          "iii": [("manipulation_error_mean", None), ("object_manipulation_error_mean", None),
                  ("manipulation_error_mean_whole_run", None), ("target_error_m", None)]}
#: Every goal with its bound, on v_c and on the object's truth: (key, index or None, bound).


def goal_items(name: str) -> list[tuple[str, int | None, float]]:
    out: list[tuple[str, int | None, float]] = []
    for key, bound in {**GOALS[name], **OBJECT_GOALS[name]}.items():
        if isinstance(bound, list):
            out.extend((key, i, b) for i, b in enumerate(bound) if b)
        else:
            out.append((key, None, bound))
    return out


# ------------------------------------------------------------------------------ running
def _key(cfg: ExperimentConfig) -> str:
    return hashlib.sha1(repr(cfg).encode()).hexdigest()[:16]


def run_cached(cfg: ExperimentConfig, figs: Path | None = None, reuse: bool = True) -> dict:
    """One run (from the cache when it holds this configuration)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{cfg.name}_n{cfg.n_robots}_s{cfg.seed}_{_key(cfg)}.json"
    if reuse and path.exists() and (figs is None or (figs / _stem(cfg, ".png")).exists()):
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    res = run_experiment(cfg, out_dir=figs)
    res.pop("_series", None)
    res["wall_time_s"] = round(time.perf_counter() - t0, 2)
    if "figure" in res:
        res["figure"] = str(Path(res["figure"]).relative_to(figs.parent)) if figs else None
    text = json.dumps(res, indent=2, default=_json_default) + "\n"
    path.write_text(text)
    if figs is not None:
        (figs / _stem(cfg, ".json")).write_text(text)
    state = "ok" if res["ok"] else "FAILED: " + "; ".join(res["failures"])
    print(f"({cfg.name}) N={cfg.n_robots} seed={cfg.seed}: {res['wall_time_s']:.1f} s, {state}",
          file=sys.stderr, flush=True)
    return json.loads(text)


def cached(cfg: ExperimentConfig) -> dict | None:
    p = CACHE / f"{cfg.name}_n{cfg.n_robots}_s{cfg.seed}_{_key(cfg)}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _stem(cfg: ExperimentConfig, ext: str) -> str:
    return f"experiment_{cfg.name}_n{cfg.n_robots}{ext}"


def _json_default(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


#: Robustness variants: (group, label, N, config overrides).
def robustness_variants() -> list[tuple[str, str, int, dict]]:
    """One change each against the defaults. (Bounded by the CPU of a shared machine: the
    ends of the ranges the goals are asked to hold over, and the friction model switched off.)
    """
    v: list[tuple[str, str, int, dict]] = []
    for n in (2, 4):
        v.append(("joint friction", f"0.05 N m, N = {n}", n,
                  {"arm": ArmParams(frictionloss=0.05)}))
    v.append(("joint friction", "0.05 N m, no compensation, N = 2", 2,
              {"arm": ArmParams(frictionloss=0.05), "friction_identified": 0.0}))
    for m in (0.25, 2.0):
        v.append(("object mass", f"{m} kg, N = 2", 2, {"object_mass": m}))
    # 30 N / N per pad carries 30 μ N: a 4 kg object needs more, as a lab would set it
    v.append(("object mass", "4.0 kg, N = 4, 15 N per pad", 4,
              {"object_mass": 4.0, "squeeze": 15.0}))
    for n in (2, 4):
        v.append(("pad friction", f"μ = 0.5, N = {n}", n,
                  {"arm": ArmParams(friction=(0.5, 0.0015, 0.0002))}))
    return v


# ------------------------------------------------------------------------------ formatting
def _fmt(v: object) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        return f"{v:.2e}" if v != 0 and (abs(v) < 1e-2 or abs(v) >= 1e3) else f"{v:.3g}"
    return str(v)


def _yz(v: object) -> object:
    return v[1:] if isinstance(v, list) and len(v) == 3 else v


def _paper(name: str, key: str, yz: bool) -> object:
    v = PAPER[name].get(key)
    return _yz(v) if yz else v


def _goal(name: str, key: str, yz: bool) -> str:
    g = GOALS[name].get(key, OBJECT_GOALS[name].get(key))
    if key == "velocity_error_peak_start" or key == "velocity_error_peak_end":
        g = GOALS[name].get("velocity_error_peak")
    if g is None:
        return {"object_dropped": "no", "target_error_m": f"≤ {TARGET_TOL_M}",
                "target_error_rad": f"≤ {TARGET_TOL_RAD}", "pad_contact_lost_s": "0",
                "pads_below_two_s": "0", "slip_path_max_m": f"≤ {SLIP_MAX_M:g}"}.get(key, "")
    return "≤ " + _fmt(_yz(g) if yz else g)


def _metric(res: dict, key: str, idx: int | None) -> float:
    v = res.get(key)
    if v is None:
        return math.nan
    return float(v[idx]) if idx is not None else float(v)


# ------------------------------------------------------------------------------ figures
def figure_seeds(spread: dict, path: Path) -> Path:
    """Each experiment's key metrics over seeds: mean ± std per N, as a share of the goal."""
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for a, name in zip(ax, NAMES, strict=True):
        for key, idx in SPREAD[name]:
            bound = GOALS[name].get(key)
            if isinstance(bound, list):
                bound = bound[idx]
            if key == "target_error_m":
                bound = TARGET_TOL_M
            if not bound:
                continue
            ns, mu, sd = [], [], []
            for n, vals in sorted(spread.get(name, {}).items()):
                x = np.array([abs(_metric(r, key, idx)) for r in vals]) / bound
                ns.append(n)
                mu.append(np.mean(x))
                sd.append(np.std(x))
            lab = key.replace("_error", "").replace("velocity", "v") + (
                f"[{'xyz'[idx]}]" if idx is not None else "")
            a.errorbar(ns, mu, yerr=sd, marker="o", capsize=3, label=lab)
        a.axhline(1.0, color="k", lw=0.8, ls="--")
        a.set_title(TITLES[name])
        a.set_xlabel("N robots")
        a.set_ylabel("|metric| / goal bound")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Seeds: mean ± std of |metric| / goal (≤ 1: met)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _worst_ratio(name: str, res: dict) -> float:
    """The largest |metric| / goal bound of a run (goals of the paper's window and target)."""
    worst = max(res.get("target_error_m", math.nan) / TARGET_TOL_M,
                res.get("target_error_rad", math.nan) / TARGET_TOL_RAD)
    for x in _ratios(name, res).values():  # v_c and the object's truth
        if math.isfinite(x):
            worst = max(worst, x)
    return worst


def figure_robustness(rob: list[tuple[str, str, int, dict]], path: Path) -> Path:
    """For each variant the worst |metric| / goal of (i), (ii), (iii): ≤ 1 means all met."""
    labels = [f"{g}: {lab}" for g, lab, _, _ in rob]
    fig, ax = plt.subplots(figsize=(11, 0.35 * len(labels) + 1.5))
    y = np.arange(len(labels))
    for k, name in enumerate(NAMES):
        vals = [(_worst_ratio(name, r[3][name]) if r[3].get(name) else np.nan) for r in rob]
        ax.barh(y + (k - 1) * 0.27, vals, height=0.27, label=TITLES[name])
        for yy, v, r in zip(y, vals, rob, strict=True):
            res = r[3].get(name)
            if res is not None and (res["object_dropped"] or res["pad_contact_lost_s"] > 0):
                ax.text(v * 1.05, yy + (k - 1) * 0.27,
                        "dropped" if res["object_dropped"] else "pad lost contact",
                        fontsize=6, va="center", color="red")
    ax.axvline(1.0, color="k", ls="--", lw=0.8)
    ax.set_yticks(y, labels, fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("worst |metric| / goal bound (window goals and target; ≤ 1: met; a drop "
                  "or a pad losing contact is marked in red)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------ markdown
PARAMS = """## Parameters and where they come from

| parameter | value | source / reason |
|---|---|---|
| arm kinematics, limits, link masses | `sim/team/lwr.py` | KUKA LWR 4+ figures (DH offsets 0.31/0.40/0.39/0.078 m, ±170°/±120°, 176/100/30 N m); link inertias are solid-cylinder approximations (KUKA publishes none) |
| reflected rotor inertia | 0.3 … 0.05 kg m² | our estimate for harmonic-drive joints; without it the paper's rotational damping makes the 1 kHz loop unstable on the bare links (see `sim/team/lwr.py`) |
| joint viscous damping / Coulomb friction (plant) | 0.05 N m s/rad / 0.005 N m | what is left of a torque-controlled LWR joint's friction behind its joint-torque loop; an assumption (no datasheet gives it). The robustness section runs 0.02 and 0.05 N m |
| joint friction compensation (controller) | 80 % of the plant's Coulomb and viscous values, tanh smoothing 0.002 rad/s; the Coulomb term read from q̇_ref + g q̇, q̇_ref = J^# W v_c^d the joint velocity the cooperative reference asks for, g the gate of the measured q̇ (1 while ‖v_c^d‖ > 0, fading to 0 over 0.5 s once the reference stops) | a friction model identified on the robot, as real torque controllers carry; the 20 % error stands for the identification error. Led by the reference it leads the motion out of rest and through its reversals, as a friction feed-forward does; the gate keeps the measured q̇ from kicking a joint that breaks away from rest (the tanh steps from 0 to f̂_c within 2 mrad/s): with integral action on, that kick threw the team 0.8 mm past its set point at 0.05 N m (`host/controller/friction.py`) |
| online identification of the Coulomb coefficient (controller) | γ = 5 1/s, full rate from \\|q̇_ref\\| = 0.05 rad/s on, f̂_c within 0.8 … 1.5 × the identified value | the adaptive Coulomb compensation (a friction observer of the model's parameter): ḟ̂_c = γ clip(q̇_ref / 0.05, ±1) τ_fb per joint, τ_fb the joint torque of the cooperative feedback; what pushes a joint with its motion throughout is friction the model lacks, inertia and load errors push with and against it in turn. The range is the identification's own uncertainty (−20 % … +50 %); (0.5, 2.0) let joints that barely move drift to its ends and (ii) N = 4 at 0.05 N m missed (peak 0.0188 rad/s on the object) |
| integral action on the cooperative pose error (controller) | K_I = min(nominal, 0.3 D k / λ_max(M_c)) per block, every step (nominal 1000 N/(m s) ×3, 10 N m/(rad s) ×3; ≈ 520, 375, 190–215 N/(m s) at N = 2, 4, 8 in (i)'s held pose); \\|h_c^I\\| ≤ 5 N, 0.5 N m per axis; integrates only while ‖Δp_c‖ ≤ 5 mm and ‖Δθ_c‖ ≤ 0.05 rad; restarted at each latch | the integral part of an industrial arm's Cartesian PID against constant disturbances (the friction the model lacks, the load the feed-forward has not identified): the paper's impedance leaves them at d / k_c, and a static error that differs between the start and the end of a motion is the paper's mean velocity error (at 0.05 N m, (i) N = 2 started its window 1.04 mm off and missed by a factor 3). Routh: K_I < D k / λ_max along each eigenvector of the team's cooperative inertia M_c; the fixed 1000 N/(m s) was 0.6 of that bound at N = 2, 0.8 at N = 4 and above it at N = 8, so the gain is scheduled down to 0.3 of it (`Gains.integral_routh_share`), the state rescaled so that h_c^I does not jump at a gain change (docs/controller.md, "What a real torque-controlled arm adds"; K_I = 3000 N/(m s) oscillated at N = 2: peak 0.015 m/s). Bounded and banded so that the impedance the paper asks for holds everywhere else (`host/controller/integral.py`; on in the session too, `Gains`) |
| relative rotational stiffness κ_r (controller) | 50 N m/rad | the paper gives none (was 15, κ_c's value). Only κ_r holds a point-contact pad's orientation to the object's (its rolling resistance is ≈ 3 mN m), and the formation (13) follows the pads' orientations: at 15 N m/rad a 2 kg object's lift-off pitched the two pads of N = 2 by ±43 mrad against each other and turned the object by 0.052 rad (target missed); 50 N m/rad holds them to ±13 mrad (0.016 rad), damping ratio ≈ 1 with the wrist's rotational inertia and D_r's 5 N m s/rad |
| pad | sphere, radius 2 cm, 50 g, below the wrist F/T sensor | a soft fingertip pad |
| pad sliding friction μ | 1.0 (robustness: 0.5) | silicone or polyurethane rubber on a dry hard surface: μ ≈ 0.5–1.2 (rubber friction; e.g. Persson, *Sliding Friction*, 2000) |
| pad torsional friction | 0.003 m | Hertz contact of the soft pad: a = (3 F R / 4 E*)^(1/3) ≈ 5.5 mm at F = 15 N, R = 2 cm, E ≈ 1 MPa (silicone, ν = 0.5); full-slip torsional moment of a Hertz patch (3π/16) μ a F (K. L. Johnson, *Contact Mechanics*, 1985, Ch. 7) → 3e-3 m × F |
| pad rolling friction | 0.0002 m | hysteresis rolling resistance of a viscoelastic sphere, of the order of (3/16) α a with a loss fraction α ≈ 0.1–0.2 for rubber (Johnson, Ch. 9) → 1.5–2e-4 m |
| pad contact parameters win | `priority="1"` on the pad | MuJoCo otherwise mixes each friction component by maximum and takes the larger condim; with the priority the pad's own values govern pad–object contacts |
| object | 0.2 m box (N ≤ 4) or upright cylinder 0.2 m across and tall (N ≥ 5), 0.5 kg (robustness 0.25–4 kg), friction (1, 0.02, 0.001) against the table | the object–table contact only matters before lift-off; a box has four faces for the pads, a cylinder one normal per pad |
| held squeeze per pad | 30 N / N (15 N at N = 2, as in the paper) | the two-arm grasp's total shared by the pads: the same margin against the 0.5 kg object's weight for every N, and the turn of (ii) stays free of the squeeze's drag (see "What limits N = 6 and 8") |
| contact softness | solref 0.005 s, solimp (0.95, 0.99, 1 mm) | MuJoCo's stiff-contact range; a 15 N squeeze indents ≈ 1 mm |
| the pads' friction rows | an explicit pair per pad and the object, the pad's friction and condim, `solreffriction` 1 ms (two physics steps, MuJoCo's stability limit) | MuJoCo holds a sticking contact only by a velocity feedback of rate b = 2 / (d_max τ) on the slip, and drops the J̇ q̇ of a moving arm's contact point from it, so that a sticking pad slides at J̇ q̇ / b: 40–55 µm/s while the team moves in (i) at τ = 5 ms, 8 µm/s at 1 ms (see "The creep") |
| MuJoCo noslip solver | 10 iterations | a second pass over every friction row without the soft constraint's regularisation: a pad inside its friction cone no longer creeps under the object's weight (68 µm/s at rest before, N = 2, 0.5 kg), and a joint's Coulomb friction now holds it at rest (stiction) instead of letting it creep (0.19 mrad/s at 60 % of the friction torque before) |
| slip bound (judge, part of the drop rule) | 1 mm per pad and run: the path ∫ \\|v_slip\\| dt of the pad over the object at the contact | below the tangential displacement a soft pad takes elastically before it slides as a whole: Mindlin's partial slip of a Hertz contact, δ = 3 μ P / (16 G a) with G = E / 3 ≈ 0.33 MPa: 1.5 mm at 15 N (a = 5.5 mm), 0.6 mm at 3.75 N (K. L. Johnson, *Contact Mechanics*, 1985, Ch. 7); more is gross slip. MuJoCo's friction has no tangential elasticity, so what the judge sees is slip |
| contact rule (judge) | fewer than two pads ≥ 0.5 N off the table: a failure at once; one pad below 0.5 N while ≥ 2 press: lost contact from 10 ms at a stretch on | one pad cannot hold an object by friction, so no dip below two pads is chatter. A single pad that dips while at least two others press leaves the object held by them; such a dip (1–4 ms at lift-off at N = 8 while this was built) is the pad's load passing through zero while its neighbours take it; the tables give how long the dips last in each run (`pad_contact_chatter_s`) and how far the object slid over a pad during them (`dip_slip_path_max_m`) |
| procedure: settles, lift-off | settle 3 s after the grasp, after the prelude and after the load freeze (was 1.5 s); the prelude lifts the first 5 mm in 1.5 s and holds 1 s before the rest of the move | the team's slow relaxation after a move (≈ 3 s at N = 2) was still under way when the window started (−115 µm/s in y): the window's mean error measured it (1.5e-5 m/s of the 2.3e-5 goal). The slow first lift lets the pads take a heavy object's weight from the table before it moves sideways: at 2 kg the lift and the y move together dragged its lower edge over the table, and it bounced there with fewer than two pads pressing in 13–21 dips of 1–4 ms |
| wrist F/T noise (experiments) | white 1.0 N / 0.05 N m per axis, constant bias 1σ 2.0 N / 0.1 N m per arm, seeded | the paper's h^m is the LWR's external-wrench estimate from its joint torques (Sec. IV-A). An assumption: no datasheet figure for that estimate's noise was at hand, so 1 N (and a 2 N bias) is our estimate of its order, deliberately pessimistic; a dedicated wrist F/T sensor would be one to two orders of magnitude better. The (iv) session keeps `SensorNoise()` (0.1 N, 0.05 N bias) |
| controller gains | D_c = diag(200,200,200,5,5,5), k_c = 500, κ_c = 15, D_r = diag(300,300,300,5,5,5), k_r = 500 | the paper (Sec. IV-A); κ_r = 50 (above), k_ns = 10 are the controller's defaults where the paper is silent |
"""  # noqa: E501 - one markdown table row per line


#: Measured while building this (seed 0, one change against the defaults each); kept as text
#: because re-running them is beyond a regeneration's CPU budget.
NOTES_CREEP = """## The creep: why the object moved in every grasp, and the contact model that holds it

![creep](figures/creep.png)

Measured while building this ((i), N = 2, seed 0, 0.5 kg, the controller before these
changes; the sliding of each pad's material point over the object's at their contact,
`MujocoTeam.pad_contact_motion`, evaluation only):

| contact model | slip at rest (object's weight only) | slip while the team moves along y | object over the pads in the 16 s window |
|---|---|---|---|
| before: geoms' solref (τ = 5 ms), no noslip | 68 µm/s, down | the rest rate −40 … −55 µm/s (up) | 779 µm down; object mean z error −5.0e-5 m/s |
| impratio 100 (was 10) | 7 µm/s | −40 … −55 µm/s | 206 µm up |
| solimp (0.99, 0.999) on the pads | 13 µm/s | −40 … −55 µm/s | 106 µm up |
| noslip, 10 iterations (50, or a tolerance of 1e-12: the same) | 0 | −40 … −55 µm/s | 319 µm up; mean z +1.9e-5 |
| noslip, pads without rolling friction (condim 4), or a 0.25 ms step | 0 | the same | the same |
| friction rows τ = 1 ms | 14 µm/s | −8 … −10 µm/s | 135 µm down |
| **friction rows τ = 1 ms and noslip (now)** | **0** | **−8 … −10 µm/s** | **71 µm up; mean z +1.4e-6** |

Two causes, both of MuJoCo's soft contacts, not of the controller (its v_c, the pads' own
motion, could not see either):

- **At rest, the friction's regularisation.** A soft friction row obeys a = −b v − R f, so a
  steady tangential load f (a pad carrying half the object's weight) makes it slide at
  R f / b: 68 µm/s at 0.5 kg, four times that at 2 kg. Stiffer friction (impratio) shrinks
  it; the noslip solver, a second pass over every friction row with R = 0, removes it.
- **In motion, the J̇ q̇ of the arm.** MuJoCo solves its constraints at the acceleration level
  without the velocity-product term J̇ q̇ of the contact point's Jacobian (it leaves the drift
  to the velocity feedback −b v). A pad carried by a moving arm has J̇ q̇ ≈ 0.02 m/s² at the
  team's 0.07 m/s (measured: the constraint velocity gains 9 µm/s from the change of J in
  every 0.5 ms step, and the feedback takes 20 % of it out), so a sticking pad slides at
  J̇ q̇ / b = 44 µm/s with b = 2 / (d_max τ) = 400 1/s. It does not depend on the step, the
  noslip solver or condim (it is the same in all rows above with τ = 5 ms); only b does. With
  the friction rows' τ at two physics steps (1 ms, the least MuJoCo keeps stable;
  `solreffriction` of an explicit pad–object pair, the normal softness unchanged) b is five
  times larger and so is the slip smaller.

The judge reads this slip directly: a pad that slides more than 1 mm over the object in a run
fails the drop rule (the slip bound in the parameters). Before, every run at N = 2 and 3 did
(1.06–2.85 mm); {slip_after}. With the object's true velocity in the paper's metrics, the
creep showed as a mean error: (i) N = 2 z −5.0e-5 m/s (the controller's v_c: −3.6e-6), (i)
N = 3 y −6.3 … −7.8e-5 m/s, three times the goal (the box's faces meet three pads off their
normals, and those pads slid 2.8 mm). Noslip also makes the joints' Coulomb friction hold a
joint at rest (MuJoCo's frictionloss rows are friction rows too), which is what a joint's dry
friction does; the controller additions below are what it then takes.
"""  # noqa: E501 - one markdown table row per line

NOTES_ADDITIONS = """## The controller additions and what they meet

Each is in the control layer (`host/controller/`), tested against its invariants (the
integral adds exactly −K_I ∫ e_c dt to h_c and stays within its bound; a constant 2 N push
leaves d / k_c = 4 mm under the paper's impedance and less than 2 % of it with the integral;
the identification's rate is the finite difference of its update and it moves an unknown
Coulomb friction's estimate towards the truth), and runs in the one control tick both the
experiments and the teleoperation session use:

- **Integral action on the cooperative pose error** (`host.controller.integral`, in `Gains`:
  on in the session as well). What it meets: the static error a joint's dry friction leaves
  after a move. At 0.05 N m per joint (i) N = 2 started its window 1.04 mm off the set point
  and ended it 0.12 mm off: mean y error −7.3e-5 m/s; with it, both ends are within a few
  tenths of a millimetre of each other. Its gain is scheduled with the team's inertia, every
  step: K_I = min(nominal, 0.3 D k / λ_max) per block, λ_max the largest eigenvalue of the
  cooperative inertia M_c (Routh; docs/controller.md, "What a real torque-controlled arm
  adds"). The fixed nominal gain was above the Routh bound at N = 8: the loop's slow 0.3 Hz
  pair grew through (i)'s window, and (i) N = 8 seeds 1–4 and N = 6 seed 3 failed with it.
- **The measured q̇ in the friction feed-forward only while the reference moves** and **the
  Coulomb coefficient identified online** (`host.controller.friction`; used by the
  experiments, which carry a friction model; the session has none, as before). The gate
  removes the breakaway kick that made the integral hunt; the identification learns the
  friction the model lacks: at 0.05 N m, (ii) N = 4 lagged the first reversals by half the
  commanded rate (peak 0.026 rad/s) with the model at 80 %, and meets its goals once the
  model learns (see the robustness table).
- **κ_r = 50 N m/rad** (in `Gains`: the session's as well): it holds the pads' orientations
  against a heavy object's lift-off (2 kg, (ii), N = 2: target 0.052 → 0.016 rad).
- **The load estimate frozen at its mean** (`host.controller.grasp.LoadCompensation.average`,
  used by (i) and (ii); the session does not freeze it): the estimate is frozen 3 s before the
  window at the mean of the measured load over the 3 s settle before the freeze, not at the
  2 Hz low-pass's last sample. That sample kept about 0.2 N of the wrist sensors' noise as a
  constant force, which moved the held object 0.4 mm at N = 6 (k_c = 500 N/m) in the 3 s
  before the window; the integral, scheduled to ≈ 280 N/(m s) there and pushing against the
  joints' dry friction, had not removed it when the window began, and the window's mean
  error measured it: (i) N = 6 seed 0 mean y −2.58e-5 m/s (goal 2.3e-5) before, 1.5e-6
  after; N = 8 seed 3 1.9e-5 (short of the margin) before, −2.4e-6 after. The mean's noise
  is about a third of the low-pass's (tests/controller/test_grasp.py).
- **The procedure**: 3 s settles and a slow first 5 mm of lift. Not a controller change; the
  paper's window is unchanged.
- **A squeeze adapted to the load was not what it took**: 25 N per pad instead of 15 N (a
  governor's answer to a 2 kg load) cleared (i)'s dips at 2 kg but made (ii) worse (target
  0.057 rad, object mean ω −9.5e-4 rad/s: the squeeze drags the turn, as at large N), so the
  squeeze stays 30 N / N.
- **(iv)**: the scripted operator waits for its squeeze to settle before it lifts (within 1 N
  of its 12 N target for 0.5 s, at most 4 s longer than the planned close;
  `host.operators.scripted`).
"""

NOTES_LARGE_N = """## What limits N = 6 and 8

- **(i) at N = 6 and 8 over seeds.** With the fixed integral gain (i) at N = 8 seeds 1–4
  missed the peak goal in z (8.3e-3 … 9.9e-3 m/s against 4.4e-3) and N = 6 seed 3 the mean y
  goal (−3.1e-5 m/s against 2.3e-5): the gain was above the Routh bound of the team's inertia
  at N = 8, and the loop's slow pair grew through the window. With the gain scheduled with
  the inertia N = 8 passed, but N = 6 seed 0 then missed the mean y goal narrowly (−2.58e-5
  m/s on v_c, −2.65e-5 on the object): the frozen load estimate's noise (the controller
  additions, above). With the estimate frozen at its mean every seed 0–4 at N = 6 and 8
  meets every goal of (i), on v_c and on the object, with the 30 % margin (the margins
  table; the closest is the mean y error at N = 8, 0.64 of its bound).
- **(ii): the squeeze per pad.** With 15 N on every pad (the two-arm grasp's squeeze), (ii)
  misses its goals from N = 6 on and the team turns at about half the commanded rate at
  N = 8 (seed 0: mean −2.55e-3 rad/s, peak 0.0348 rad/s); the lag grows with N F. Measured
  at N = 8, one 6 s period, one change each: without sensor noise, without the posture
  stiffness, without joint friction, without the load compensation, with uniform centroid
  weights, with zero pad torsional and rolling friction: no change (mean −4.1e-3 … −4.4e-3,
  peak ≈ 0.035); pad rolling friction 0.05 m (a rigid grasp, not plausible for a 2 cm pad):
  peak 5.9e-3; 5 N per pad: mean −7.7e-4, peak 9.7e-3; four times κ_c and the rotational D_c:
  peak 0.012, mean −1.7e-3 (missed). So the squeeze on point-contact pads, not the gains, is
  what the turn fights, and the experiments share the two-arm grasp's 30 N among the N pads
  (30/N N each, `ExperimentConfig.squeeze_per_pad`), which keeps the grip's margin on the
  0.5 kg object (N μ F = 30 N against 4.9 N) and meets (ii)'s goals at N = 6 and 8 with
  every seed run, with the 30 % margin (the margins table). A heavier
  object needs more (the 4 kg robustness run sets 15 N per pad; the heavy-object table uses
  the default and shows where it stops).
- **The object for N ≥ 5 is a cylinder.** Six or eight pads on a circle meet a box's four
  faces obliquely or at its vertical edges; in (iii) at N = 6 two neighbouring pads slid along
  a face into each other, and at N = 8 one pad carried nothing for 0.56 s of the hold. An
  upright cylinder of the same 0.2 m diameter is met along its normal by every pad
  (`sim.team.scene.SceneConfig.shape`; `ExperimentConfig(object_shape="box")` reproduces the
  box).
- **(iii): every pad approaches until it touches.** With the first impact ending every
  approach, pads still in the air at N ≥ 6 were left unloaded; now a pad that feels contact
  waits (its velocity, and its share of the centroid's, set to zero), and once all touch all
  approach together until the impact force (2 F, the paper's 30 N at N = 2). N = 2 gives the
  same figures as before. At N = 8 the pads can still bounce at the impact: one pad then
  carries less than 0.5 N for some milliseconds after it while the object, squeezed off its
  table by the impacts, is off its support. The pads' contact of (iii) is therefore judged on
  the hold after the impact window (0.2 s after the latch, the interval the paper's goal
  judges as the impact); the bounce is reported apart, as `pad_contact_lost_impact_s` (its
  row in the (iii) table), and is not a failure.
- **Joint friction of 0.05 N m (ten times the default).** Read from the measured joint velocity
  alone, the compensation did nothing for a joint held at rest by its dry friction; led by the
  reference it left (i) N = 2 and 4 (mean y) and (ii) N = 4 (peak 0.025 rad/s) missing, and the
  part of the friction the model does not know was what stopped them (with the model exact,
  (ii) N = 4 peaked at 0.0036). With the integral action, the gate and the online
  identification (above) all four meet their goals, on v_c and on the object (the robustness
  table gives each run's worst ratio to its bound; (i) N = 4 comes closest, its mean y error
  2.2e-5 m/s on v_c, 0.96 of the goal, 0.90 on the object: inside the goal, short of the
  30 % margin). Without the compensation (the robustness table's row) (i) N = 2 misses the
  mean y goal (−4.3e-5 m/s) and (ii) N = 2 its peak ω on v_c and the mean and the peak on
  the object (0.050, −1.1e-3 and 0.060 rad/s).
- **Heavy objects at N = 2.** Two point contacts hold the object about the line through
  them only by their torsional friction (3e-3 m × 15 N ≈ 0.045 N m per pad) and the pads'
  orientations only by κ_r: at 2 kg the lift-off pitched the pads against each other and the
  formation, which follows the pads' orientations, turned the object by 0.052 rad in (ii)
  (κ_r = 15; 0.016 rad at κ_r = 50). The heavy-object table shows where the default squeeze
  stops; a larger squeeze, a wider pad or a third arm is what holds more.
"""

#: (iv)'s felt force against the emulated fingers' truth: measured by hand (docs/session.md), kept
#: here so that a regeneration keeps it
NOTES_IV = """## (iv): the felt force against the truth

Experiment (iv), the human pick and place through the whole system, is described in
docs/session.md. This section gives what its felt-force figures show against the emulated
fingers' ground truth. This script does not regenerate it: the runs were made by hand with
`thimble-host experiment iv --robots 2 --json` and once more with `--hold 120` (the object held
still at the top of the lift for two more minutes). Seed 0: the fingers are drawn at 698 N/m
(thumb) and 1227 N/m (index). FORCE rendering. "FSR-based" is the existing
`felt_force_error_*`: the State's `force` (the device's estimate) against F*. "True" is the
emulated finger's force against F*, over the same samples (docs/session.md, "Felt force against
the truth"). Both runs shared this 2-core machine with other test suites: real time was lost
each time (real-time factor 0.53 and 0.59, the loop stalled for 13 s and 94 s of the session).
The figures are as measured, with the failures listed.

| run | manipulation [s] | FSR-based rms (max) | true rms (max) | true bias | estimate vs true: rms, bias | States joined | failures |
|---|---|---|---|---|---|---|---|
| `--robots 2` | 7.0 | 0.018 N, 1.0 % (0.078 N) | 0.059 N, 3.1 % (0.161 N) | −0.046 N, −2.4 % | 0.058 N, 3.2 %; +2.6 % | 1400 of 1400 | real time lost |
| `--robots 2 --hold 120` | 127.0 | 0.098 N, 5.2 % (2.15 N) | 0.104 N, 5.5 % (2.15 N) | −0.028 N, −1.5 % | 0.042 N, 2.2 %; +1.2 % | 25396 of 25396 | real time lost; a thimble in SAFE for 0.19 s while held |

Per thimble, in the plain run: the thumb's true error is 4.1 % rms with a bias of −3.8 % (its
estimate reads 4.0 % high); the index's is 1.8 % with −1.1 %.

At a steady squeeze the FSR-based figure understates the felt-force error about threefold. The
force loop regulates on the estimate, so the estimate matches F* within 1 %. The finger gets
2.4 % less than that, because the estimate reads 2.6 % high (the loading's partial hysteresis
and the press's repeatability: docs/device.md, "What is left, and why").

Over the two-minute hold, the true bias stays between −0.5 and −2.4 % in every 10 s of the
hold, for both thimbles, with no drift: the estimate corrects the FSR's creep. The rms over the
hold comes mostly from the host's stalls on the loaded machine. The 10 s segments with a stall
have 3–16 % rms, FSR-based and true alike. The others have 1.6–2.4 % true and 0.7–1.1 %
FSR-based:

| hold, from the end of the lift's motion [s] | 0–10 | 10–20 | 20–30 | 30–40 | 40–50 | 50–60 | 60–70 | 70–80 | 80–90 | 90–100 | 100–110 | 110–120 |
|---|---|---|---|---|---|---|---|---|---|---|---|---|
| thumb: true bias / true rms [%] | −2.1 / 2.3 | −1.3 / 1.7 | −0.2 / 7.5 | −1.6 / 1.8 | −0.8 / 7.9 | −1.9 / 4.7 | −1.8 / 2.1 | −1.4 / 1.6 | −1.4 / 1.7 | −1.2 / 8.3 | −2.2 / 8.3 | −1.0 / 3.1 |
| index: true bias / true rms [%] | −2.1 / 2.4 | −1.4 / 1.8 | −2.4 / 16.0 | −1.6 / 1.9 | −0.5 / 5.9 | −1.7 / 3.1 | −1.7 / 2.0 | −1.4 / 1.8 | −1.4 / 1.7 | −0.6 / 7.2 | −2.0 / 7.9 | −0.5 / 3.1 |
"""  # noqa: E501 - one markdown table row per line


def _tables(results: dict, robots: list[int]) -> list[str]:
    L: list[str] = []
    for name in NAMES:
        L.append(f"## {TITLES[name]}\n")
        L.append(f"The paper's window: {WINDOWS[name]}. 'Whole run' is every control period "
                 "after the grasp was made (for (i) and (ii): the lift-off and the prelude "
                 "move, t < 0 in the figures, and the profile; for (iii): the approach, the "
                 "impact and the manipulation).\n")
        L.append("| quantity | paper | goal | " + " | ".join(f"N = {n}" for n in robots) + " |")
        L.append("|" + "---|" * (3 + len(robots)))
        for key, label, yz in ROWS[name] + COMMON_ROWS:
            cells = []
            for n in robots:
                r = results.get((name, n))
                v = None if r is None else r.get(key)
                cells.append(_fmt(_yz(v) if yz else v))
            paper = _paper(name, key, yz) if not key.endswith("whole_run") else None
            L.append(f"| {label} | {_fmt(paper)} | {_goal(name, key, yz)} | "
                     + " | ".join(cells) + " |")
        verdict = []
        for n in robots:
            r = results.get((name, n))
            if r is None:
                verdict.append("not run")
            else:
                verdict.append("**ok**" if r["ok"]
                               else "**FAILED**: " + "; ".join(r["failures"]))
        L.append("| **verdict** | | | " + " | ".join(verdict) + " |")
        L.append("| wall time [s] | | | " + " | ".join(
            _fmt(results[(name, n)].get("wall_time_s")) if (name, n) in results else "—"
            for n in robots) + " |\n")
        for n in robots:
            if (name, n) in results:
                L.append(f"![{TITLES[name]}, N = {n}](figures/experiment_{name}_n{n}.png)\n")
    return L


def _spread_tables(spread: dict) -> list[str]:
    L = ["## Spread over seeds\n",
         "Each seed draws new wrist-sensor noise and biases; they reach the controller through "
         "the tare, the contact detection and the load compensation, so the runs differ. "
         "mean ± std over the seeds run (count in brackets), and how many of them failed.\n",
         "| experiment | N | metric | mean ± std | goal | failed runs |",
         "|---|---|---|---|---|---|"]
    for name in NAMES:
        for n, vals in sorted(spread.get(name, {}).items()):
            nfail = sum(not r["ok"] for r in vals)
            seeds = sorted(r["seed"] for r in vals)
            for key, idx in SPREAD[name]:
                x = np.array([_metric(r, key, idx) for r in vals])
                g = GOALS[name].get(key, OBJECT_GOALS[name].get(key))
                if isinstance(g, list):
                    g = g[idx]
                if key == "target_error_m":
                    g = TARGET_TOL_M
                lab = key + (f" [{'xyz'[idx]}]" if idx is not None else "")
                L.append(f"| ({name}) | {n} | {lab} | {_fmt(float(np.mean(x)))} ± "
                         f"{_fmt(float(np.std(x)))} ({len(x)}) | "
                         f"{'≤ ' + _fmt(g) if g else '— (whole run)'} | "
                         f"{nfail} of {len(vals)} (seeds {seeds[0]}–{seeds[-1]}) |")
    L.append("\n![seeds](figures/seeds.png)\n")
    return L


def _robustness_tables(rob: list) -> list[str]:
    L = ["## Robustness ranges\n",
         "Each variant changes one thing against the defaults (seed 0) and runs (i), (ii), "
         "(iii). The figure shows, per run, the worst ratio of a window goal's metric (and the "
         "target error) to its bound, on v_c and on the object's truth: at most 1 means "
         f"every goal met, at most {1 - MARGIN:.2f} with the {100 * MARGIN:.0f} % margin.\n",
         "| variant | (i) | (ii) | (iii) |", "|---|---|---|---|"]
    for group, lab, _n, res in rob:
        cells = []
        for name in NAMES:
            r = res.get(name)
            if r is None:
                cells.append("not run")
            elif r["ok"]:
                w = _worst_ratio(name, r)
                cells.append(f"ok (worst {w:.2f}" + (
                    f", **short** of the {100 * MARGIN:.0f} % margin)" if w > 1 - MARGIN
                    else ")"))
            else:
                cells.append("**FAILED**: " + "; ".join(r["failures"]))
        L.append(f"| {group}: {lab} | " + " | ".join(cells) + " |")
    L.append("\n![robustness](figures/robustness.png)\n")
    return L


def _heavy_table(heavy: dict) -> list[str]:
    L = ["## Heavy objects in (iii)\n",
         "The object's mass raised until the grasp fails (seed 0, the default squeeze of "
         "30 N / N per pad and μ = 1 unchanged: friction can carry at most N μ F = 30 N). "
         "The drop verdict uses "
         "MuJoCo's contact forces taken after each constraint solve; it must be monotone in "
         "the mass.\n",
         "| N | mass [kg] | dropped | slip path max [m] (≤ 0.001) | object vs the grasp frame, "
         "max [m] | smallest pad force held [N] | target error [m] | failures |",
         "|---|---|---|---|---|---|---|---|"]
    for (n, m), r in sorted(heavy.items()):
        L.append(f"| {n} | {m:g} | {_fmt(r['object_dropped'])} | "
                 f"{_fmt(r.get('slip_path_max_m'))} | "
                 f"{_fmt(r['max_object_slip_m'])} | {_fmt(r.get('pad_force_min_held'))} | "
                 f"{_fmt(r['target_error_m'])} | {'; '.join(r['failures']) or '—'} |")
    for n in sorted({k[0] for k in heavy}):
        d = [heavy[(n, m)]["object_dropped"] for m in HEAVY_MASSES.get(n, ())
             if (n, m) in heavy]
        mono = all(not a or b for a, b in zip(d, d[1:], strict=False))
        L.append(f"\nN = {n}: drop verdicts over increasing mass "
                 f"{'are monotone' if mono else '**are not monotone**'}.")
    L.append("")
    return L


def _ratios(name: str, res: dict) -> dict[str, float]:
    """|metric| / bound of every goal of a run, on v_c and on the object's truth (label →
    ratio; NaN where the run lacks the metric)."""
    out = {}
    for key, idx, bound in goal_items(name):
        v = res.get(key)
        x = math.nan if v is None else abs(float(v[idx] if idx is not None else v))
        out[key + (f" [{'xyz'[idx]}]" if idx is not None else "")] = x / bound
    return out


def _margin_tables(spread: dict) -> list[str]:
    """Every goal, on v_c and on the object's true motion: the worst |metric| / bound over
    the seeds run, per N; ≤ 1 − MARGIN keeps the margin asked for."""
    lim = 1.0 - MARGIN
    L = ["## Margins on the paper's goals, on v_c and on the object's true motion\n",
         f"The worst |metric| / bound over the seeds run (per N: "
         f"{_seed_counts(spread)}) for every goal, on the "
         f"controller's v_c and on the object's true velocity (the simulator's, evaluation "
         f"only). The runs are to keep a margin of {100 * MARGIN:.0f} %: a ratio above "
         f"{lim:.2f} is marked **short**, above 1 **missed**.\n"]
    for name in NAMES:
        ns = sorted(spread.get(name, {}))
        if not ns:
            continue
        L.append(f"{TITLES[name]}:\n")
        L.append("| goal | " + " | ".join(f"N = {n}" for n in ns) + " |")
        L.append("|---|" + "---|" * len(ns))
        labels = list(_ratios(name, spread[name][ns[0]][0]))
        for lab in labels:
            cells = []
            for n in ns:
                w = max((_ratios(name, r).get(lab, math.nan) for r in spread[name][n]),
                        default=math.nan)
                tag = "" if not math.isfinite(w) or w <= lim else (
                    " **short**" if w <= 1.0 else " **missed**")
                cells.append(f"{w:.2f}{tag}" if math.isfinite(w) else "—")
            L.append(f"| {lab} | " + " | ".join(cells) + " |")
        L.append("")
    return L


def _seed_counts(spread: dict) -> str:
    """"N = 2: seeds 0–4, N = 3: seed 0, …" over the experiments' spread."""
    by_n: dict[int, set[int]] = {}
    for d in spread.values():
        for n, vals in d.items():
            by_n.setdefault(n, set()).update(r["seed"] for r in vals)
    return ", ".join(f"N = {n}: " + (f"seed {min(s)}" if len(s) == 1 else
                                     f"seeds {min(s)}–{max(s)}" if len(s) == max(s) - min(s) + 1
                                     else "seeds " + ", ".join(map(str, sorted(s))))
                     for n, s in sorted(by_n.items()))


def _group_seeds(labels: list[str]) -> list[str]:
    """["x seed 1", "x seed 2", "y, (i)", "y, (ii)"] → ["x seeds 1, 2", "y: (i), (ii)"] (in
    the order of first appearance)."""
    out: dict[tuple[str, str], list[str]] = {}
    for lab in labels:
        head, sep, tail = lab.rpartition(" seed ")
        if sep and tail.isdigit():
            out.setdefault((head, " seed"), []).append(tail)
            continue
        head, sep, tail = lab.rpartition(", (")
        if sep:
            out.setdefault((head, ":"), []).append("(" + tail)
        else:
            out.setdefault((lab, ""), [])
    return [h + (f"{w}{'s' if w == ' seed' and len(s) > 1 else ''} " + ", ".join(s) if s else "")
            for (h, w), s in out.items()]


#: Quoted when ``BEFORE`` is missing: the figures an outside audit measured on the controller
#: before these changes (not re-measured here; that code is gone).
BEFORE_AUDIT = """## Before these changes (outside audit)

`docs/figures/before.json`, which would put the same runs before the changes (the contact
model, the controller additions, the procedure) side by side with today's, is not in the
repository, so there is no run-by-run comparison here. What an outside audit measured on the
controller before these changes, quoted as it reported it (not re-measured in this
regeneration), against which the tables above are to be read:

| run | before the changes (outside audit) | this regeneration |
|---|---|---|
| (i) N = 2, the object's true motion | mean z error −5.0e-5 m/s (the controller's v_c showed −3.6e-6) | {i2} |
| (ii), the mean ω_z error | −3.7e-4 … −7.7e-4 rad/s, 63–96 % of the paper's bounds; 92 % at 2 kg | {ii} |
| (ii) N = 8, lift-off | ω error 0.033 rad/s | {ii8} |
| 2 kg, (i) N = 2 | 13–18 dips below two pads (22–34 ms), the object slipping 76–110 µm over a pad per dip | {kg_i} |
| joint friction 0.05 N m | (i) N = 2 failed (mean y error −6.9e-5 m/s), (ii) N = 4 failed (peak 0.025 rad/s) | {jf} |
| 2 kg, (ii) N = 2 | target missed (error 0.052 rad) | {kg_ii} |
"""  # noqa: E501 - one markdown table row per line


def _audit_today(spread: dict, rob: list, two_kg: dict) -> dict[str, str]:
    """This regeneration's figures for the rows of ``BEFORE_AUDIT`` ("not run" where absent)."""
    nr = "not run"

    def rng(xs: list[float], scale: float = 1.0, fmt: str = "{:.1e}") -> str:
        lo, hi = fmt.format(min(xs) * scale), fmt.format(max(xs) * scale)
        return lo if lo == hi else f"{lo} … {hi}"

    out = {}
    r = next((r for r in spread.get("i", {}).get(2, []) if r["seed"] == 0), None)
    out["i2"] = nr if r is None else (
        f"seed 0: mean z error {r['object_velocity_error_mean'][2]:.1e} m/s (v_c "
        f"{r['velocity_error_mean'][2]:.1e}); {_verdict(r)}")
    ii = [r for v in spread.get("ii", {}).values() for r in v]
    kg_ii = [r for (name, _s), r in two_kg.items() if name == "ii"]
    if ii:
        b = GOALS["ii"]["angular_velocity_error_mean"]
        om = [r["object_angular_velocity_error_mean"] for r in ii]
        vc = [r["angular_velocity_error_mean"] for r in ii]
        out["ii"] = (f"{len(ii)} runs at 0.5 kg: object {rng(om)} rad/s "
                     f"({rng([abs(x) / b for x in om], 100, '{:.0f}')} % of the bound), v_c "
                     f"{rng(vc)} ({rng([abs(x) / b for x in vc], 100, '{:.0f}')} %)")
        if kg_ii:
            out["ii"] += ("; 2 kg, N = 2: object " + rng(
                [abs(r["object_angular_velocity_error_mean"]) / b for r in kg_ii], 100,
                "{:.0f}") + " %")
    else:
        out["ii"] = nr
    r = next((r for r in spread.get("ii", {}).get(8, []) if r["seed"] == 0), None)
    out["ii8"] = nr if r is None else (
        f"seed 0, whole-run peak (the lift-off included): object "
        f"{r['object_angular_velocity_error_peak_whole_run']:.2g} rad/s, v_c "
        f"{r['angular_velocity_error_peak_whole_run']:.2g}")
    kg_i = [r for (name, _s), r in two_kg.items() if name == "i"]
    out["kg_i"] = nr if not kg_i else (
        f"{len(kg_i)} seeds: {rng([r['pads_below_two_dips'] for r in kg_i], fmt='{:.0f}')} dips "
        f"below two pads (longest {1e3 * max(r['pads_below_two_longest_s'] for r in kg_i):.0f}"
        f" ms), slip in a dip at most "
        f"{1e6 * max(r['dip_slip_path_max_m'] for r in kg_i):.0f} µm; "
        f"{sum(r['ok'] for r in kg_i)} of {len(kg_i)} passed")
    jf = {(lab, name): res.get(name) for _g, lab, _n, res in rob for name in NAMES}
    parts_jf = []
    for lab, name, key, idx, what in (("0.05 N m, N = 2", "i", "object_velocity_error_mean", 1,
                                       "object mean y error"),
                                      ("0.05 N m, N = 4", "ii",
                                       "object_angular_velocity_error_peak", None,
                                       "object peak")):
        r = jf.get((lab, name))
        parts_jf.append(f"({name}) N = {lab[-1]}: " + (nr if r is None else (
            f"{'passed' if r['ok'] else 'failed'} ({what} {_metric(r, key, idx):.2g}; "
            f"v_c {_metric(r, key.removeprefix('object_'), idx):.2g})")))
    out["jf"] = ", ".join(parts_jf)
    out["kg_ii"] = nr if not kg_ii else (
        f"{len(kg_ii)} seeds: target error "
        f"{rng([r['target_error_rad'] for r in kg_ii], fmt='{:.3f}')} rad; "
        f"{sum(r['ok'] for r in kg_ii)} of {len(kg_ii)} passed")
    return out


def _load_before() -> dict:
    return json.loads(BEFORE.read_text())["runs"] if BEFORE.exists() else {}


def _before_after_tables(spread: dict, rob: list, two_kg: dict) -> list[str]:
    """Today's runs against the same runs before the changes (``BEFORE``)."""
    before = _load_before()
    if not before:
        return [BEFORE_AUDIT.format(**_audit_today(spread, rob, two_kg))]
    L = ["## Before and after\n",
         "The same runs before the changes of this section's parameters (the contact model, "
         "the controller additions, the procedure), judged by today's judge (the ground-truth "
         "goals, the two-pad rule, the slip criterion): `docs/figures/before.json`, measured "
         "once (that code is gone). Per experiment and N, over the seeds both have: the runs "
         "that passed every check, the worst |metric| / bound on v_c and on the object's "
         "truth, and the largest path a pad slid over the object.\n",
         "| experiment | N | seeds | passed before | passed after | worst v_c ratio before "
         "→ after | worst truth ratio before → after | slip path max before → after [mm] |",
         "|---|---|---|---|---|---|---|---|"]

    def worst(name: str, rs: list[dict], prefix: bool) -> float:
        vals = [x for r in rs for k, x in _ratios(name, r).items()
                if k.startswith("object_") == prefix and math.isfinite(x)]
        return max(vals, default=math.nan)

    for name in NAMES:
        for n, after in sorted(spread.get(name, {}).items()):
            pairs = [(before.get(f"{name}_n{n}_s{r['seed']}"), r) for r in after]
            pairs = [(b, a) for b, a in pairs if b is not None]
            if not pairs:
                continue
            bs, as_ = [b for b, _ in pairs], [a for _, a in pairs]
            seeds = sorted(a["seed"] for a in as_)
            L.append(f"| ({name}) | {n} | {seeds[0]}–{seeds[-1]} | "
                     f"{sum(b['ok'] for b in bs)} of {len(bs)} | "
                     f"{sum(a['ok'] for a in as_)} of {len(as_)} | "
                     f"{worst(name, bs, False):.2f} → {worst(name, as_, False):.2f} | "
                     f"{worst(name, bs, True):.2f} → {worst(name, as_, True):.2f} | "
                     f"{1e3 * max(b['slip_path_max_m'] for b in bs):.2f} → "
                     f"{1e3 * max(a['slip_path_max_m'] for a in as_):.2f} |")
    L.append("")
    rows = [(f"joint friction 0.05 N m, N = {n}", name, f"{name}_n{n}_s0_f05", res.get(name))
            for _g, lab, n, res in rob if lab == f"0.05 N m, N = {n}" for name in NAMES]
    rows += [(f"object mass 2 kg, N = 2, seed {s_}", name, f"{name}_n2_s{s_}_m2", r)
             for (name, s_), r in sorted(two_kg.items())]
    if rows:
        L.append("| run | experiment | before | after |")
        L.append("|---|---|---|---|")
        for lab, name, key, r in rows:
            b = before.get(key)
            if b is None or r is None:
                continue
            L.append(f"| {lab} | ({name}) | {_verdict(b)} | {_verdict(r)} |")
        L.append("")
    return L


def _verdict(r: dict) -> str:
    return "ok" if r["ok"] else "**FAILED**: " + "; ".join(r["failures"])


def _two_kg_table(two_kg: dict) -> list[str]:
    if not two_kg:
        return []
    L = ["## A 2 kg object at N = 2: the two-pad rule and the slip\n",
         f"(i) and (ii), seeds {', '.join(str(s) for s in sorted({k[1] for k in two_kg}))}, "
         f"judged with no grace time below two pads and the slip "
         f"criterion (no pad may slide more than {1e3 * SLIP_MAX_M:g} mm over the object).\n",
         "| experiment | seed | below two pads [s] | dips | slip path max [m] | slip in a "
         "dip, max [m] | target [m, rad] | verdict |", "|---|---|---|---|---|---|---|---|"]
    for (name, seed), r in sorted(two_kg.items()):
        L.append(f"| ({name}) | {seed} | {_fmt(r.get('pads_below_two_s'))} | "
                 f"{r.get('pads_below_two_dips')} | {_fmt(r.get('slip_path_max_m'))} | "
                 f"{_fmt(r.get('dip_slip_path_max_m'))} | {_fmt(r['target_error_m'])}, "
                 f"{_fmt(r['target_error_rad'])} | {_verdict(r)} |")
    L.append("")
    return L


def creep_series(cfg: ExperimentConfig, cached_only: bool = False) -> dict | None:
    """The grasp's slip over time of one run (cached): t [s], the path the worst pad slid
    over the object ∫ |v_slip| dt [m], and the object's vertical position against the
    cooperative set point's, ∫ (v_obj,z − v_c,z^d) dt [m], from the grasp on."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"creep_{cfg.name}_n{cfg.n_robots}_{_key(cfg)}.npz"
    if path.exists():
        with np.load(path) as d:
            return {k: d[k] for k in d.files}
    if cached_only:
        return None
    s = run_experiment(cfg)["_series"]
    held = s["held"].astype(bool)
    dt = 1e-3
    slip = np.linalg.norm(s["pad_slip_v"][held], axis=2)  # (T, N)
    out = {"t": s["t"][held], "slip_path": np.max(np.cumsum(slip, axis=0) * dt, axis=1),
           "obj_z": np.cumsum(s["v_obj"][held, 2] - s["v_c_d"][held, 2]) * dt}
    np.savez_compressed(path, **out)
    return out


def creep_configs() -> list[tuple[float, str, str, str, ExperimentConfig]]:
    """The creep figure's runs: (mass, line style, label, colour, configuration)."""
    return [(mass, ls, label, color,
             replace(ExperimentConfig(name="i", n_robots=2, seed=0, object_mass=mass),
                     scene_options=opts))
            for mass, ls in ((0.5, "-"), (2.0, "--"))
            for label, opts, color in (("before: soft friction rows, no noslip", OLD_CONTACT,
                                        "C3"),
                                       ("after: friction rows τ = 1 ms, noslip", (), "C0"))]


def figure_creep(path: Path, cached_only: bool = False) -> Path | None:
    """The creep: (i), N = 2, seed 0, 0.5 kg and 2 kg, the contact model before and after
    (today's controller and procedure on both). With ``cached_only`` None (and no figure)
    unless all four series are cached."""
    series = [creep_series(c[-1], cached_only) for c in creep_configs()]
    if any(d is None for d in series):
        return None
    fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
    for (mass, ls, label, color, _cfg), d in zip(creep_configs(), series, strict=True):
        ax[0].plot(d["t"], 1e3 * d["slip_path"], ls, color=color, label=f"{label}, {mass:g} kg")
        ax[1].plot(d["t"], 1e3 * d["obj_z"], ls, color=color, label=f"{label}, {mass:g} kg")
    ax[0].axhline(1e3 * SLIP_MAX_M, color="k", lw=0.8, ls=":", label="slip bound")
    ax[0].set_ylabel("path the worst pad slid over the object [mm]")
    ax[1].set_ylabel("object z vs the set point's, since the grasp [mm]")
    for a in ax:
        a.axvline(0.0, color="k", lw=0.6)
        a.set_xlabel("t [s] (0: start of the paper's window; before it the lift and settles)")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("The creep of the grasp: experiment (i), N = 2, seed 0")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_markdown(out: Path, results: dict, robots: list[int], spread: dict,
                   rob: list, heavy: dict | None = None, two_kg: dict | None = None,
                   not_run: list[str] | None = None) -> Path:
    L: list[str] = []
    L.append("# The paper's experiments (i)–(iii), reproduced in simulation\n")
    L.append("Generated by `.venv/bin/python scripts/run_experiments.py` (`make experiments`). "
             "Seed 0 for the tables and figures per N; sensor noise on; the object unknown to "
             "the controller, which never reads its true state. Each run is also "
             "`thimble-host experiment {i,ii,iii} --robots N [--seed S] --json`; with "
             "`--check` the command exits 1 when the run failed.\n")
    L.append("## Setup\n")
    L.append(
        "- Team: N simulated KUKA LWR 4+ arms, torque controlled at 1 kHz over MuJoCo (2 "
        "physics steps of 0.5 ms per control period), bases on a circle of radius 0.73 m.\n"
        "- Object: 0.5 kg on a small table, a 0.2 m box for N ≤ 4 and an upright cylinder of "
        "0.2 m diameter for N ≥ 5 (see below), held by one spherical pad per arm by contact "
        "friction only.\n"
        "- Sensing: a 6-axis F/T sensor per wrist (MuJoCo force + torque sensors), pad weight "
        "compensated, with noise and a constant bias (below). The controller reads h_m only "
        "after its own tare (the mean over 0.2 s with the pads in free space).\n"
        "- Controller: `host.controller.team_controller.TeamController`, the paper's (20), "
        "(24) with its gains, plus what a real controller adds, each stated: an identified "
        "joint friction model (`host/controller/friction.py`), and, from the lift on, the "
        "object's load fed forward from the measured wrench, h_ff = −LP(h_c^m) (2 Hz, "
        "`host.controller.grasp.LoadCompensation`), frozen before the paper's window in (i) "
        "and (ii) so that sensor noise adds no velocity error there (frozen as the mean over "
        "the 3 s before: the low-pass's last sample kept about 0.2 N of noise as an offset, "
        "0.4 mm of pose error at N = 6); in (iii) it follows the "
        "lift; integral action on the cooperative pose error, bounded "
        "(`host.controller.integral`); the friction model's Coulomb coefficient identified "
        "online (see \"The controller additions\").\n")
    L.append("## Procedure\n")
    L.append(
        "- (i), (ii): latch the grasp frame with the pads 1 cm from the object; tare the wrist "
        "sensors; close along the normals at 0.05 m/s until a pad feels contact (tared "
        "squeeze, 20 Hz low-pass, above max(1 N, 5σ of the filtered noise) for 3 ms: "
        "`host.controller.grasp.SqueezeSensing`); ramp the relative set point to the pure "
        "squeeze of F = 30 N / N per pad (15 N at N = 2, 3.75 N at N = 8: see below) with "
        "the moment preload for N ≥ 3 "
        "(`host.controller.grasp.squeeze_set_point`; the teleoperation session uses the same "
        "preload from the measured squeeze, `MomentPreload`); settle 3 s — the grasp is "
        "made; the prelude (minimum-jerk cooperative moves) lifts the object by its first 5 mm "
        "in 1.5 s and holds 1 s (the pads take the weight from the table), then lifts it to "
        "5 cm and, for (i), moves it −0.178 m in y in 2.5 s; settle 3 s, freeze the load "
        "estimate as the mean of the measured load over that settle, settle 3 s; then the "
        "paper's profile.\n"
        "- (iii): pads 5 cm from the object; tare; every end effector approaches at 0.05 m/s "
        "along its normal, a pad that feels contact waiting for the others, then all until "
        "the largest filtered squeeze reaches 2 F (the paper's 30 N at N = 2); then a fixed "
        "relative set point (the contact distance minus the squeeze depth of F, with the "
        "moment preload) "
        "holds the grasp while the cooperative subtask lifts the object by 0.178 m in 4 s and "
        "holds it (5 s in all).\n"
        f"- Judged per run (`failures` in its JSON, `FAILED:` lines on stderr): a drop (the "
        f"object moves > 3 cm from the grasp frame, fewer than two pads at {PAD_MIN_FORCE} N "
        f"for > 50 ms while the object is off the table, a pad slides more than "
        f"{1e3 * SLIP_MAX_M:g} mm over the object in the run (the slip criterion: the pad's "
        f"material point against the object's at their contact, MuJoCo's), or it falls); "
        f"fewer than two pads at {PAD_MIN_FORCE} N while the object is off the table at any "
        f"moment, with no grace time (`pads_below_two_s`; one pad cannot hold an object by "
        f"friction); a single pad below {PAD_MIN_FORCE} N while at least two others press "
        f"for ≥ {1000 * PAD_LOSS_MIN_S:.0f} ms at a stretch (shorter dips are contact chatter "
        f"at a change of load, as at lift-off for large N, reported as "
        f"`pad_contact_chatter_s` with the slip during every dip, `dip_slip_path_max_m`; for "
        f"(iii) after the impact window: the bounce at the impact is reported as "
        f"`pad_contact_lost_impact_s`); the target (the "
        f"object's displacement since the "
        f"grasp against the cooperative set point's, ≤ {TARGET_TOL_M} m and "
        f"≤ {TARGET_TOL_RAD} rad); a contact detected before any pad touched; the pads' mean "
        f"normal force within ±{100 * SQUEEZE_TOL:.0f} % of the set point F and every pad "
        f"≥ {PAD_SHARE_MIN:.2f} of the mean; the paper's goals on the paper's window, on "
        f"the controller's v_c and on the object's true velocity (the simulator's, "
        f"`object_*`; for (iii) each pad's velocity relative to the object at their "
        f"contact). The "
        "contact forces are MuJoCo's, taken after each physics step's constraint solve "
        "(`tests/sim/test_contact_forces.py` checks them against the object's momentum "
        "balance).\n")
    L.append(PARAMS)
    bad = [(k, r) for k, r in sorted(results.items(), key=lambda x: (x[0][1], x[0][0]))
           if not r["ok"]]
    L.append("## Failed runs (seed 0)\n")
    all_run = all((name, n) in results for n in robots for name in NAMES)
    if bad:
        L.append("Every seed-0 run that did not pass, with what failed (as measured; nothing "
                 "was tuned away):\n")
        for (name, n), r in bad:
            L.append(f"- ({name}), N = {n}: " + "; ".join(r["failures"]))
        L.append("")
    else:
        L.append("None: every seed-0 run of the matrix passed every check.\n" if all_run
                 else "None of the seed-0 runs made failed a check.\n")
    others = ([f"spread: ({name}) N = {n} seed {r['seed']}" for name, d in spread.items()
               for n, v in sorted(d.items()) for r in v if not r["ok"] and r["seed"] != 0]
              + [f"robustness: {g}: {lab}, ({name})" for g, lab, _n, res in rob
                 for name, r in res.items() if not r["ok"]]
              + [f"2 kg: ({name}) N = 2 seed {s_}" for (name, s_), r in sorted(
                  (two_kg or {}).items()) if not r["ok"]]
              + [f"heavy objects: (iii) N = {n} {m:g} kg" for (n, m), r in sorted(
                  (heavy or {}).items()) if not r["ok"]])
    made = (sum(len(v) for d in spread.values() for v in d.values())
            + sum(len(res) for *_x, res in rob) + len(two_kg or {}) + len(heavy or {}))
    L.append("Outside the seed-0 matrix, " + (
        f"{len(others)} run(s) failed (their tables give what failed): "
        + "; ".join(others) + "." if others else
        f"none of the runs made failed ({made} with the seeds, the robustness, the 2 kg and "
        "the heavy-object runs).") + "\n")
    missing = not_run if not_run is not None else [
        f"({name}) N = {n} seed 0" for n in robots for name in NAMES
        if (name, n) not in results]
    if missing:
        L.append("Not run in this regeneration (absent from the tables, figures and counts "
                 "below; nothing was estimated in their place):\n")
        L.extend(f"- {m}" for m in _group_seeds(missing))
        L.append("")
    L.append("Wall times are those of a machine shared with other work (2 cores, load ≈ 1–8 "
             "while these ran): several times longer than on an idle core.\n")
    L.extend(_tables(results, robots))
    L.extend(_margin_tables(spread))
    L.extend(_before_after_tables(spread, rob, two_kg or {}))
    default_runs = {(r["experiment"], r["n_robots"], r["seed"]): r for r in list(
        results.values()) + [r for d in spread.values() for v in d.values() for r in v]}
    slips = [r["slip_path_max_m"] for r in default_runs.values()
             if r.get("slip_path_max_m") is not None]
    over = sum(x > SLIP_MAX_M for x in slips)
    L.append(NOTES_CREEP.format(slip_after=(
        "of this regeneration's runs at the default 0.5 kg (the matrix and the seeds) "
        + (f"{over} of {len(slips)} did" if over else f"none of {len(slips)} does")
        + f" (the largest path: {1e3 * max(slips):.2f} mm)") if slips else
        "this regeneration has no run at the default mass to compare"))
    L.extend(_spread_tables(spread))
    L.extend(_robustness_tables(rob))
    L.extend(_two_kg_table(two_kg or {}))
    if heavy:
        L.extend(_heavy_table(heavy))
    L.append(NOTES_ADDITIONS)
    L.append(NOTES_LARGE_N)
    L.append("## Where we differ from the paper\n")
    L.append(
        "- Our window spikes are smaller than the paper's, at every N and seed run: on the "
        "real robots the object's "
        "dynamics and the joint-torque based wrench estimate act on the impedance; here the "
        "pads are nearly rigid and the controller's model is MuJoCo's own. The whole-run "
        "figures include the lift-off, where the object's weight is taken on; that interval "
        "has the largest errors of the run and is outside the paper's window.\n"
        "- (iii): with stiff contacts the measured squeeze passes 2 F (30 N at N = 2) within a "
        "few control periods of the contact, so the approach ends at the contact (at N > 2, "
        "at the last pad's); the impact error is "
        "taken from the contact to 0.2 s after it. Our approach is overdamped (D_r = 300 N s/m "
        "on a few kg), so the overshoot is small where the paper saw 3.2e-2 m/s.\n"
        "- The friction compensation and the load compensation are not in the paper's "
        "control law; they are what a real controller adds, and the robustness section shows "
        "what happens without the friction model.\n"
        "- For N = 3 the pads meet the box faces off their normals (the box has four faces); "
        "friction carries the difference. For N ≥ 5 the object is a cylinder.\n"
        "- The squeeze per pad falls with N (30 N / N); the paper, with two arms, squeezed "
        "with 15 N each.\n")
    L.append(NOTES_IV)
    path = out / "experiments.md"
    path.write_text("\n".join(L) + "\n")
    return path


def _seeds(spec: str) -> list[int]:
    if "-" in spec:
        a, b = spec.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in spec.split(",")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="2,3,4,6,8", help="N values of the matrix (seed 0)")
    ap.add_argument("--seeds", default="0-4", help="seeds of the spread, e.g. 0-4 or 0,1,2")
    ap.add_argument("--seed-robots", default="2,3,4,6,8", help="N values of the spread")
    ap.add_argument("--no-robustness", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--markdown-only", action="store_true",
                    help="no runs: rewrite experiments.md and the summary figures from the cache")
    ap.add_argument("--parts", default=",".join(PARTS),
                    help="what to run, of " + ",".join(PARTS) + " (default all)")
    ap.add_argument("--variant", action="append", default=[],
                    help="run only the robustness variants whose 'group: label' contains "
                         "this text (repeatable; default all)")
    args = ap.parse_args(argv)
    run = {x.strip() for x in args.parts.split(",") if x.strip()}
    if unknown := run - set(PARTS):
        ap.error(f"--parts: unknown {sorted(unknown)}; allowed {','.join(PARTS)}")
    # shown in the markdown (from the cache when not run now; absent from it: not run)
    parts = set(PARTS) - ({"heavy", "robustness", "two-kg", "creep"}
                          if args.no_robustness else set())
    run = set() if args.markdown_only else run & parts
    wanted = [w for w in args.variant if w]
    robots = [int(x) for x in args.robots.split(",")]
    seed_robots = [int(x) for x in args.seed_robots.split(",")] if args.seed_robots else []
    seeds = _seeds(args.seeds)
    figs = args.out / "figures"
    figs.mkdir(parents=True, exist_ok=True)

    not_run: list[str] = []  # what the markdown lists as not run (absent from the cache)

    def get(cfg: ExperimentConfig, part: str, label: str,
            with_fig: bool = False) -> dict | None:
        if part not in run:
            r = cached(cfg)
            if r is None and label not in not_run:
                not_run.append(label)
            return r
        return run_cached(cfg, figs if with_fig else None)

    results: dict = {}
    for n in robots:  # the matrix first: seed 0, figures
        for name in NAMES:
            r = get(ExperimentConfig(name=name, n_robots=n, seed=0), "matrix",
                    f"({name}) N = {n} seed 0", with_fig=True)
            if r is not None:
                results[(name, n)] = r
    spread: dict = {}

    def seeds_for(n: int) -> None:
        for name in NAMES:
            vals = []
            for s in seeds:
                r = get(ExperimentConfig(name=name, n_robots=n, seed=s),
                        "matrix" if s == 0 and n in robots else "spread",
                        f"({name}) N = {n} seed 0" if s == 0 and n in robots
                        else f"spread: ({name}) N = {n} seed {s}")
                if r is not None:
                    vals.append(r)
            if vals:
                spread.setdefault(name, {})[n] = vals

    # on a shared machine the order decides what a time-limited regeneration holds: the
    # heavy-object sweep, the spread at the smallest N, the robustness ranges, then the
    # spread at the other N
    heavy: dict = {}
    if "heavy" in parts:  # heavy objects in (iii): the drop verdict must be monotone
        for n, masses in HEAVY_MASSES.items():
            for m in masses:
                r = get(ExperimentConfig(name="iii", n_robots=n, seed=0, object_mass=m),
                        "heavy", f"heavy objects: (iii) N = {n} {m:g} kg")
                if r is not None:
                    heavy[(n, m)] = r
    if seed_robots:
        seeds_for(seed_robots[0])
    rob: list = []
    if "robustness" in parts:
        variants = sorted(robustness_variants(), key=lambda v: v[2])  # N = 2 variants first
        for group, lab, n, over in variants:
            kept = not wanted or any(w in f"{group}: {lab}" for w in wanted)
            res = {}
            for name in NAMES:
                cfg = replace(ExperimentConfig(name=name, n_robots=n, seed=0), **over)
                r = get(cfg, "robustness" if kept else "-",
                        f"robustness: {group}: {lab}, ({name})")
                if r is not None:
                    res[name] = r
            rob.append((group, lab, n, res))
        figure_robustness(rob, figs / "robustness.png")
    two_kg: dict = {}
    if "two-kg" in parts:  # the two-pad rule and the slip at 2 kg, N = 2, five seeds
        for name in ("i", "ii"):
            for s_ in seeds:
                r = get(ExperimentConfig(name=name, n_robots=2, seed=s_, object_mass=2.0),
                        "two-kg", f"2 kg: ({name}) N = 2 seed {s_}")
                if r is not None:
                    two_kg[(name, s_)] = r
    if "creep" in parts:
        if figure_creep(figs / "creep.png", cached_only="creep" not in run) is None:
            not_run.append("the creep figure's runs ((i) N = 2, 0.5 and 2 kg, the contact "
                           "model before and after)")
    if "robustness" in parts:
        (figs / "robustness.json").write_text(json.dumps(
            [{"group": g, "variant": lab, "n_robots": n,
              **{k: {"ok": r["ok"], "failures": r["failures"]} for k, r in res.items()}}
             for g, lab, n, res in rob], indent=2) + "\n")
    for n in seed_robots[1:]:
        seeds_for(n)
    if spread:
        figure_seeds(spread, figs / "seeds.png")
        (figs / "seeds.json").write_text(json.dumps(
            {name: {str(n): [{"seed": r["seed"], "ok": r["ok"],
                              **{k: r.get(k) for k, _ in SPREAD[name]}} for r in vals]
                    for n, vals in d.items()} for name, d in spread.items()}, indent=2) + "\n")
    path = write_markdown(args.out, results, robots, spread, rob, heavy, two_kg, not_run)
    print(f"wrote {path} and {figs}/", file=sys.stderr)
    bad = [(k, r["failures"]) for k, r in results.items() if not r["ok"]]
    for (name, n), f in bad:
        print(f"FAILED: ({name}) N={n}: " + "; ".join(f), file=sys.stderr)
    return 1 if bad else 0


__all__ = ["main", "FT_NOISE"]

if __name__ == "__main__":
    sys.exit(main())
