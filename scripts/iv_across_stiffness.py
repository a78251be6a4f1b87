"""Experiment (iv) across finger stiffness: run (or read) the runs and draw one figure.

    .venv/bin/python scripts/iv_across_stiffness.py [--out DIR] [--runs DIR] [--skip-runs]
        [--recompute]

Runs, one at a time, ``thimble-host experiment iv --json --finger-stiffness K`` for
K = 250, 500, 1000, 2000 N/m at N = 2, K = 500, 2000 at N = 3 and 4, and the open-loop
``--rendering pose`` at N = 2 for 250, 1000, 2000 N/m (about 25–60 s of wall time each); each
run's JSON goes to ``<runs>/<name>.json`` (``n<N>_k<K>``, ``pose_n2_k<K>``). ``--skip-runs``
only reads them; ``--recompute`` computes the metrics again from each run's recording
(``<runs>/<name>/iv_n<N>.mcap``) with the current session_report. Writes
``<out>/experiment_iv_stiffness.png`` and ``.json`` (the figures drawn), by default into
docs/figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402

FORCE_RUNS = [(2, k) for k in (250, 500, 1000, 2000)] + [(n, k) for n in (3, 4)
                                                         for k in (500, 2000)]
POSE_RUNS = [(2, k) for k in (250, 1000, 2000)]
KEYS = ("internal_force_mean", "internal_force_std", "internal_force_sigma_mean",
        "felt_force_error_rms", "felt_force_error_rms_pct", "felt_force_error_max",
        "device_safe_s", "rendering_saturated_s", "object_dropped", "place_error",
        "feedback_correlation", "feedback_correlation_manipulation", "felt_and_real_part",
        "device_safe_s_session", "haptic", "felt_force_error_rms_active", "rendering_clipped_s",
        "closing_limited_s")


def _run(name: str, n: int, k: int, rendering: str, runs: Path) -> None:
    out = runs / name
    cmd = [sys.executable, "-m", "host.cli.main", "experiment", "iv", "--json",
           "--no-progress", "--robots", str(n), "--finger-stiffness", str(k), "--rendering",
           rendering, "--out", str(out)]
    print(" ".join(cmd[2:]), file=sys.stderr)
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{name}: exit {res.returncode}\n{res.stderr[-2000:]}")
    (runs / f"{name}.json").write_text(res.stdout)


def _load(runs: Path, name: str, n: int, recompute: bool) -> dict | None:
    p = runs / f"{name}.json"
    if not p.is_file() or not p.read_text().strip():
        return None
    m = json.loads(p.read_text())
    if recompute:
        from host.experiments import session_report as sr
        from host.experiments.outcome import clean
        from host.recording.recorder import read_recording

        m2 = sr.metrics(sr.series(read_recording(runs / name / f"iv_n{n}.mcap")))
        m2["goals"] = sr.goal_check(m2)
        m.update(clean(m2))
    row = {k: m.get(k) for k in KEYS}
    row["goals_met"] = bool(m.get("goals")) and all(m["goals"].values())
    row["missed"] = [g for g, ok in (m.get("goals") or {}).items() if not ok]
    s = m.get("session", {})
    row.update({k: s.get(k) for k in ("max_lag_s", "stalled_s", "realtime_factor",
                                       "commands_kept_alive")})
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--runs", type=Path, default=Path("out/iv_stiffness"))
    ap.add_argument("--skip-runs", action="store_true")
    ap.add_argument("--recompute", action="store_true")
    args = ap.parse_args()
    args.runs.mkdir(parents=True, exist_ok=True)
    table: dict[str, dict] = {}
    for rendering, runs in (("force", FORCE_RUNS), ("pose", POSE_RUNS)):
        for n, k in runs:
            name = f"n{n}_k{k}" if rendering == "force" else f"pose_n{n}_k{k}"
            if not args.skip_runs:
                _run(name, n, k, rendering, args.runs)
            row = _load(args.runs, name, n, args.recompute)
            if row is not None:
                table[name] = {"n_robots": n, "finger_stiffness_n_m": k, "rendering": rendering,
                               **row}
    if not table:
        print("no runs found", file=sys.stderr)
        return 1
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    marks = {2: "o", 3: "s", 4: "^"}
    for _name, r in sorted(table.items()):
        n = r["n_robots"]
        k = r["finger_stiffness_n_m"] * {2: 1.0, 3: 1.04, 4: 1.08}[n]  # side by side
        col = "tab:blue" if r["rendering"] == "force" else "tab:red"
        lab = f"{r['rendering']}, N = {n}"
        ax[0].errorbar(k, r["internal_force_mean"], yerr=r["internal_force_std"], fmt=marks[n],
                       color=col, capsize=3, label=lab)
        ax[1].plot(k, max(r["felt_force_error_rms_pct"], 0.3), marks[n], color=col, label=lab)
        ax[2].plot(k, r["device_safe_s"], marks[n], color=col, label=lab)
    ax[0].axhspan(10.8, 13.2, color="0.9", zorder=0)
    ax[0].set_ylabel("internal force at the robots [N]\n(manipulation mean ± std)")
    ax[1].axhline(10.0, color="0.5", ls=":")
    ax[1].set_ylabel("felt force error rms [% of the set point]")
    ax[1].set_yscale("log")
    ax[2].set_ylabel("time a thimble was in SAFE\nduring the grasp [s]")
    for a in ax:
        a.set_xscale("log")
        a.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        a.set_xticks([250, 500, 1000, 2000], ["250", "500", "1000", "2000"])
        a.set_xlabel("emulated finger stiffness [N/m] (the host assumes nothing)")
        a.grid(alpha=0.3)
    h, lab = ax[0].get_legend_handles_labels()
    uniq = dict(zip(lab, h, strict=True))
    ax[0].legend(uniq.values(), uniq.keys(), fontsize=8, loc="lower left")
    fig.suptitle("Experiment (iv) across finger stiffness: FORCE rendering (closed on the FSR) "
                 "vs the open-loop POSE mapping (grey band: 12 N ± 10 %)")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "experiment_iv_stiffness.png"
    fig.savefig(png, dpi=100)
    (args.out / "experiment_iv_stiffness.json").write_text(json.dumps(table, indent=2) + "\n")
    for name, r in sorted(table.items()):
        print(f"{name:<14} F {r['internal_force_mean']:6.2f} ± {r['internal_force_std']:4.2f} N  "
              f"felt {r['felt_force_error_rms_pct']:6.1f} %  safe {r['device_safe_s']:5.2f} s  "
              f"sat {r['rendering_saturated_s']:5.2f} s  drop {r['object_dropped']}  "
              f"goals {'all' if r['goals_met'] else r['missed']}")
    print(f"wrote {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
