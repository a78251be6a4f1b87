#!/usr/bin/env python3
"""Regenerate docs/experiments.md and docs/figures/: the paper's experiments (i)–(iii) on the
simulated LWR team for N = 2, 3, 4, 6, 8, the spread over seeds, and the robustness ranges.

    .venv/bin/python scripts/run_experiments.py [--robots 2,3,4,6,8] [--seeds 0-9]
        [--seed-robots 2,3,4,6,8] [--no-robustness] [--out docs] [--markdown-only]

Every run is cached as JSON under out/experiments_cache/ (keyed by its configuration), so an
interrupted regeneration resumes, and ``--markdown-only`` rewrites the markdown from the cache
(runs not in it are listed as not run). Runs are sequential (one core). Exit code 1 when any
seed-0 run of the matrix failed (drop, lost contact, target missed, goal missed), as
``thimble-host experiment ... --check`` does.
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
    PAD_LOSS_MIN_S,
    PAD_MIN_FORCE,
    PAD_SHARE_MIN,
    PAPER,
    SQUEEZE_TOL,
    TARGET_TOL_M,
    TARGET_TOL_RAD,
    WINDOWS,
    ExperimentConfig,
)
from host.experiments.runner import run_experiment  # noqa: E402
from sim.team.lwr import ArmParams  # noqa: E402

NAMES = ("i", "ii", "iii")
HEAVY_MASSES = {2: (1.0, 2.0, 4.0, 6.0), 4: (2.0, 4.0, 6.0)}  # [kg] per N, (iii)
CACHE = ROOT / "out" / "experiments_cache"
TITLES = {"i": "(i) cooperative translation", "ii": "(ii) cooperative rotation about z",
          "iii": "(iii) relative approach and hold"}

#: (key, label, [y,z] for 3-vectors) shown per experiment: the paper's window, then the whole
#: run after the grasp.
ROWS = {
    "i": [("velocity_error_mean", "mean error (y, z) [m/s]", True),
          ("velocity_error_rms", "RMS error (y, z) [m/s]", True),
          ("velocity_error_peak", "peak abs. error (y, z) [m/s]", True),
          ("velocity_error_peak_start", "spike in the first second (y, z) [m/s]", True),
          ("velocity_error_peak_end", "spike in the last second (y, z) [m/s]", True),
          ("velocity_error_mean_whole_run", "whole run: mean error (y, z) [m/s]", True),
          ("velocity_error_peak_whole_run", "whole run: peak abs. error (y, z) [m/s]", True)],
    "ii": [("angular_velocity_error_mean", "mean error ω_z [rad/s]", False),
           ("angular_velocity_error_mean_first_period", "mean error ω_z, first 6 s [rad/s]",
            False),
           ("angular_velocity_error_rms", "RMS error ω_z [rad/s]", False),
           ("angular_velocity_error_peak", "peak abs. error ω_z [rad/s]", False),
           ("angular_velocity_error_mean_whole_run", "whole run: mean error ω_z [rad/s]",
            False),
           ("angular_velocity_error_peak_whole_run", "whole run: peak abs. error ω_z [rad/s]",
            False)],
    "iii": [("approach_overshoot", "approach overshoot [m/s]", False),
            ("impact_error_peak", "impact peak abs. error [m/s]", False),
            ("manipulation_error_mean", "manipulation mean abs. error [m/s]", False),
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
               ("pad_force_min_held", "smallest pad normal force while held [N]", False),
               ("pad_contact_lost_s", f"pad below {PAD_MIN_FORCE} N while held, "
                f"≥ {1000 * PAD_LOSS_MIN_S:.0f} ms at a stretch [s]", False),
               ("pad_contact_chatter_s", f"pad below {PAD_MIN_FORCE} N for "
                f"< {1000 * PAD_LOSS_MIN_S:.0f} ms (chatter, not judged) [s]", False),
               ("max_object_slip_m", "object slip in the grasp, max [m]", False),
               ("object_dropped", "object dropped", False)]
#: The metric whose spread over seeds is tabulated (and the goal it is judged by).
SPREAD = {"i": [("velocity_error_mean", 1), ("velocity_error_mean", 2),
                ("velocity_error_peak", 1), ("velocity_error_peak", 2),
                ("velocity_error_peak_whole_run", 1), ("velocity_error_peak_whole_run", 2)],
          "ii": [("angular_velocity_error_mean", None), ("angular_velocity_error_peak", None),
                 ("angular_velocity_error_peak_whole_run", None)],
          "iii": [("manipulation_error_mean", None), ("manipulation_error_mean_whole_run", None),
                  ("target_error_m", None)]}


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
    g = GOALS[name].get(key)
    if key == "velocity_error_peak_start" or key == "velocity_error_peak_end":
        g = GOALS[name].get("velocity_error_peak")
    if g is None:
        return {"object_dropped": "no", "target_error_m": f"≤ {TARGET_TOL_M}",
                "pad_contact_lost_s": "0"}.get(key, "")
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
    for key, bound in GOALS[name].items():
        v = res.get(key)
        if v is None:
            continue
        if isinstance(bound, list):
            for x, b in zip(v, bound, strict=True):
                if b:
                    worst = max(worst, abs(x) / b)
        else:
            worst = max(worst, abs(v) / bound)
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
| joint friction compensation (controller) | 80 % of the plant's Coulomb and viscous values, tanh smoothing 0.002 rad/s; the Coulomb term read from q̇ + q̇_ref, q̇_ref = J^# W v_c^d the joint velocity the cooperative reference asks for | a friction model identified on the robot, as real torque controllers carry; the 20 % error stands for the identification error. Read from the measured q̇ alone it did nothing for a joint held at rest by its dry friction (the mean y error of (i), N = 2 at 0.05 N m: −9.4e-5 with it, −9.6e-5 without); led by the reference it leads the motion out of rest and through its reversals, as a friction feed-forward does (`host/controller/friction.py`) |
| pad | sphere, radius 2 cm, 50 g, below the wrist F/T sensor | a soft fingertip pad |
| pad sliding friction μ | 1.0 (robustness: 0.5) | silicone or polyurethane rubber on a dry hard surface: μ ≈ 0.5–1.2 (rubber friction; e.g. Persson, *Sliding Friction*, 2000) |
| pad torsional friction | 0.003 m | Hertz contact of the soft pad: a = (3 F R / 4 E*)^(1/3) ≈ 5.5 mm at F = 15 N, R = 2 cm, E ≈ 1 MPa (silicone, ν = 0.5); full-slip torsional moment of a Hertz patch (3π/16) μ a F (K. L. Johnson, *Contact Mechanics*, 1985, Ch. 7) → 3e-3 m × F |
| pad rolling friction | 0.0002 m | hysteresis rolling resistance of a viscoelastic sphere, of the order of (3/16) α a with a loss fraction α ≈ 0.1–0.2 for rubber (Johnson, Ch. 9) → 1.5–2e-4 m |
| pad contact parameters win | `priority="1"` on the pad | MuJoCo otherwise mixes each friction component by maximum and takes the larger condim; with the priority the pad's own values govern pad–object contacts |
| object | 0.2 m box (N ≤ 4) or upright cylinder 0.2 m across and tall (N ≥ 5), 0.5 kg (robustness 0.25–4 kg), friction (1, 0.02, 0.001) against the table | the object–table contact only matters before lift-off; a box has four faces for the pads, a cylinder one normal per pad |
| held squeeze per pad | 30 N / N (15 N at N = 2, as in the paper) | the two-arm grasp's total shared by the pads: the same margin against the 0.5 kg object's weight for every N, and the turn of (ii) stays free of the squeeze's drag (see "What limits N = 6 and 8") |
| contact softness | solref 0.005 s, solimp (0.95, 0.99, 1 mm) | MuJoCo's stiff-contact range; a 15 N squeeze indents ≈ 1 mm |
| wrist F/T noise (experiments) | white 1.0 N / 0.05 N m per axis, constant bias 1σ 2.0 N / 0.1 N m per arm, seeded | the paper's h^m is the LWR's external-wrench estimate from its joint torques (Sec. IV-A). An assumption: no datasheet figure for that estimate's noise was at hand, so 1 N (and a 2 N bias) is our estimate of its order, deliberately pessimistic; a dedicated wrist F/T sensor would be one to two orders of magnitude better. The (iv) session keeps `SensorNoise()` (0.1 N, 0.05 N bias) |
| controller gains | D_c = diag(200,200,200,5,5,5), k_c = 500, κ_c = 15, D_r = diag(300,300,300,5,5,5), k_r = 500 | the paper (Sec. IV-A); κ_r = 15, k_ns = 10 are the controller's defaults where the paper is silent |
"""  # noqa: E501 - one markdown table row per line


#: Measured while building this (seed 0, one change against the defaults each); kept as text
#: because re-running them is beyond a regeneration's CPU budget.
NOTES_LARGE_N = """## What limits N = 6 and 8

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
  0.5 kg object (N μ F = 30 N against 4.9 N) and meets the goals at N = 6 and 8. A heavier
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
  same figures as before. At N = 8 the pads still bounce at the impact: for 45 ms after it one
  pad carries less than 0.5 N while the object, squeezed 0.6 mm off its table by the
  impacts, is off its support. The pads' contact of (iii) is therefore judged on the hold
  after the impact window (0.2 s after the latch, the interval the paper's goal judges as the
  impact); the bounce is reported apart, as `pad_contact_lost_impact_s` (0.045 s at N = 8,
  seed 0), and is not a failure.
- **Joint friction of 0.05 N m (ten times the default) is where the friction model stops.**
  Read from the measured joint velocity, the compensation did nothing for a joint held at
  rest by its dry friction (the mean y error of (i) at N = 2: −9.4e-5 m/s with it, −9.6e-5
  without); led by the reference's joint velocity (`host/controller/friction.py`) it gives
  −6.9e-5 there, and (ii) at N = 2 now meets its goals (peak 0.023 → 0.016 rad/s). (i) at
  N = 2 and 4 (mean y) and (ii) at N = 4 (peak 0.025) still miss. With the model exact (100 %
  of the plant's friction instead of 80 %) (i) N = 2 gives −3.3e-5 (bound 2.3e-5) and (ii)
  N = 4 a peak of 0.0036 (met): the part of the friction the model does not know is what
  stops them. Integral action on the task error, or a disturbance observer, was not tried.
- **Heavy objects at N = 2: the object turns about the line through the two contacts.** Two
  point contacts hold the object about that line only by their torsional friction
  (3e-3 m × 15 N ≈ 0.045 N m per pad), so from ≈ 2 kg on the lift turns the object by more
  than the target's 0.05 rad (see the heavy-object table); a larger squeeze, a wider pad or a
  third arm is what holds it.
"""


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
                g = GOALS[name].get(key)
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
         "target error) to its bound: at most 1 means every goal met.\n",
         "| variant | (i) | (ii) | (iii) |", "|---|---|---|---|"]
    for group, lab, _n, res in rob:
        cells = []
        for name in NAMES:
            r = res.get(name)
            if r is None:
                cells.append("not run")
            elif r["ok"]:
                cells.append(f"ok (worst {_worst_ratio(name, r):.2f})")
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
         "| N | mass [kg] | dropped | slip max [m] | smallest pad force held [N] | "
         "target error [m] | failures |", "|---|---|---|---|---|---|---|"]
    for (n, m), r in sorted(heavy.items()):
        L.append(f"| {n} | {m:g} | {_fmt(r['object_dropped'])} | "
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


def write_markdown(out: Path, results: dict, robots: list[int], spread: dict,
                   rob: list, heavy: dict | None = None) -> Path:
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
        "and (ii) so that sensor noise adds no velocity error there; in (iii) it follows the "
        "lift.\n")
    L.append("## Procedure\n")
    L.append(
        "- (i), (ii): latch the grasp frame with the pads 1 cm from the object; tare the wrist "
        "sensors; close along the normals at 0.05 m/s until a pad feels contact (tared "
        "squeeze, 20 Hz low-pass, above max(1 N, 5σ of the filtered noise) for 3 ms: "
        "`host.controller.grasp.SqueezeSensing`); ramp the relative set point to the pure "
        "squeeze of F = 30 N / N per pad (15 N at N = 2, 3.75 N at N = 8: see below) with "
        "the moment preload for N ≥ 3 "
        "(`host.controller.grasp.squeeze_set_point`; the teleoperation session uses the same "
        "preload from the measured squeeze, `MomentPreload`); settle 1.5 s — the grasp is "
        "made; a minimum-jerk cooperative move lifts the object 5 cm and, for (i), moves it "
        "−0.178 m in y; settle 1.5 s, freeze the load estimate, settle 1.5 s; then the paper's "
        "profile.\n"
        "- (iii): pads 5 cm from the object; tare; every end effector approaches at 0.05 m/s "
        "along its normal, a pad that feels contact waiting for the others, then all until "
        "the largest filtered squeeze reaches 2 F (the paper's 30 N at N = 2); then a fixed "
        "relative set point (the contact distance minus the squeeze depth of F, with the "
        "moment preload) "
        "holds the grasp while the cooperative subtask lifts the object by 0.178 m in 4 s and "
        "holds it (5 s in all).\n"
        f"- Judged per run (`failures` in its JSON, `FAILED:` lines on stderr): a drop (the "
        f"object slips > 3 cm in the grasp, a pad below {PAD_MIN_FORCE} N for > 50 ms while "
        f"the object is off the table, or it falls); any pad below {PAD_MIN_FORCE} N for "
        f"≥ {1000 * PAD_LOSS_MIN_S:.0f} ms at a stretch while the object is held off the "
        f"table (shorter dips are contact chatter at a change of load, 1–4 ms at lift-off "
        f"at N = 8, reported as `pad_contact_chatter_s`; for (iii) after the impact window: "
        f"the bounce "
        f"at the impact is reported as `pad_contact_lost_impact_s`); the target (the "
        f"object's displacement since the "
        f"grasp against the cooperative set point's, ≤ {TARGET_TOL_M} m and "
        f"≤ {TARGET_TOL_RAD} rad); a contact detected before any pad touched; the pads' mean "
        f"normal force within ±{100 * SQUEEZE_TOL:.0f} % of the set point F and every pad "
        f"≥ {PAD_SHARE_MIN:.2f} of the mean; the paper's goals on the paper's window. The "
        "contact forces are MuJoCo's, taken after each physics step's constraint solve "
        "(`tests/sim/test_contact_forces.py` checks them against the object's momentum "
        "balance).\n")
    L.append(PARAMS)
    bad = [(k, r) for k, r in sorted(results.items(), key=lambda x: (x[0][1], x[0][0]))
           if not r["ok"]]
    L.append("## Failed runs (seed 0)\n")
    if bad:
        L.append("Every seed-0 run that did not pass, with what failed (as measured; nothing "
                 "was tuned away):\n")
        for (name, n), r in bad:
            L.append(f"- ({name}), N = {n}: " + "; ".join(r["failures"]))
        L.append("")
    else:
        L.append("None: every seed-0 run of the matrix passed every check.\n")
    missing = [f"({name}) N = {n}" for n in robots for name in NAMES
               if (name, n) not in results]
    if missing:
        L.append("Not run in this regeneration: " + ", ".join(missing) + ".\n")
    L.append("Wall times are those of a machine shared with other work (2 cores, load ≈ 4–8 "
             "while these ran): several times longer than on an idle core.\n")
    L.extend(_tables(results, robots))
    L.extend(_spread_tables(spread))
    L.extend(_robustness_tables(rob))
    if heavy:
        L.extend(_heavy_table(heavy))
    L.append(NOTES_LARGE_N)
    L.append("## Where we differ from the paper\n")
    L.append(
        "- Our window spikes are smaller than the paper's: on the real robots the object's "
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
    ap.add_argument("--seeds", default="0-9", help="seeds of the spread, e.g. 0-9 or 0,1,2")
    ap.add_argument("--seed-robots", default="2,3,4,6,8", help="N values of the spread")
    ap.add_argument("--no-robustness", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--markdown-only", action="store_true",
                    help="no runs: rewrite experiments.md and the summary figures from the cache")
    args = ap.parse_args(argv)
    robots = [int(x) for x in args.robots.split(",")]
    seed_robots = [int(x) for x in args.seed_robots.split(",")] if args.seed_robots else []
    seeds = _seeds(args.seeds)
    figs = args.out / "figures"
    figs.mkdir(parents=True, exist_ok=True)

    def get(cfg: ExperimentConfig, with_fig: bool = False) -> dict | None:
        if args.markdown_only:
            return cached(cfg)
        return run_cached(cfg, figs if with_fig else None)

    results: dict = {}
    for n in robots:  # the matrix first: seed 0, figures
        for name in NAMES:
            r = get(ExperimentConfig(name=name, n_robots=n, seed=0), with_fig=True)
            if r is not None:
                results[(name, n)] = r
    spread: dict = {}

    def seeds_for(n: int) -> None:
        for name in NAMES:
            vals = []
            for s in seeds:
                r = get(ExperimentConfig(name=name, n_robots=n, seed=s))
                if r is not None:
                    vals.append(r)
            if vals:
                spread.setdefault(name, {})[n] = vals

    # on a shared machine the order decides what a time-limited regeneration holds: the
    # heavy-object sweep, the spread at the smallest N, the robustness ranges, then the
    # spread at the other N
    heavy: dict = {}
    if not args.no_robustness:  # heavy objects in (iii): the drop verdict must be monotone
        for n, masses in HEAVY_MASSES.items():
            for m in masses:
                r = get(ExperimentConfig(name="iii", n_robots=n, seed=0, object_mass=m))
                if r is not None:
                    heavy[(n, m)] = r
    if seed_robots:
        seeds_for(seed_robots[0])
    rob: list = []
    if not args.no_robustness:
        variants = sorted(robustness_variants(), key=lambda v: v[2])  # N = 2 variants first
        for group, lab, n, over in variants:
            res = {}
            for name in NAMES:
                cfg = replace(ExperimentConfig(name=name, n_robots=n, seed=0), **over)
                r = get(cfg)
                if r is not None:
                    res[name] = r
            rob.append((group, lab, n, res))
        figure_robustness(rob, figs / "robustness.png")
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
    path = write_markdown(args.out, results, robots, spread, rob, heavy)
    print(f"wrote {path} and {figs}/", file=sys.stderr)
    bad = [(k, r["failures"]) for k, r in results.items() if not r["ok"]]
    for (name, n), f in bad:
        print(f"FAILED: ({name}) N={n}: " + "; ".join(f), file=sys.stderr)
    return 1 if bad else 0


__all__ = ["main", "FT_NOISE"]

if __name__ == "__main__":
    sys.exit(main())
