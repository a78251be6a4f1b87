"""`thimble-host experiment {i,ii,iii,iv}`: run one of the paper's experiments (Sec. IV).

Writes the figure (PNG, like the paper's Figs. 6–8) and a metrics JSON into ``--out``, prints
a short table on stdout, or with ``--json`` one JSON object on stdout. Every failure of the run
(``failures`` in the JSON: a drop, a pad that lost contact while holding, a missed target, lost
real time, a missed goal) is printed to stderr as ``FAILED: ...``; with ``--check`` the command
then exits 1. A progress bar goes to
stderr so that ``--json`` output stays clean. ``iv`` (the human pick-and-place through the
whole system) is ``host.experiments.iv``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from pi_thimble.errors import ConfigError

from host.cli.common import check_robots, output_dir, positive
from host.controller.rendering import add_rendering_arguments, check_finger_stiffness
from host.experiments import felt_truth
from host.experiments.config import ExperimentConfig
from host.experiments.iv import MAX_HOLD_S, PickPlaceConfig, PickPlaceHooks, run_pick_and_place
from host.experiments.outcome import clean, report_failures
from host.session.loop import Progress

CHOICES = ("i", "ii", "iii", "iv")


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "experiment",
        help="run one of the paper's experiments (i, ii, iii, iv) and write figures and metrics",
        description="Run one of the paper's experiments on the simulated LWR team with the "
        "paper's gains; write a PNG figure and a metrics JSON.",
    )
    p.add_argument("name", choices=CHOICES, help="which experiment (the paper's numbering)")
    p.add_argument("--robots", type=int, default=2, help="number of arms N, 2..8 (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", type=Path, default=Path("out/experiments"),
                   help="directory for figures and metrics (default out/experiments)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--viewer", action="store_true",
                   help="open the MuJoCo viewer (needs a display)")
    p.add_argument("--duration", type=float, default=None,
                   help="measured-phase duration [s] (default: the paper's)")
    p.add_argument("--hold", type=float, default=0.0, metavar="S",
                   help="(iv) the scripted operator holds the lifted object still, squeezing, "
                   "S seconds longer at the top of the lift before carrying it (default 0; "
                   "e.g. 120 for a long hold)")
    p.add_argument("--no-noise", action="store_true", help="exact wrench sensors (no noise, bias)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--check", action="store_true",
                   help="exit 1 when the run failed: object dropped, a pad lost contact while "
                   "holding, target missed, real time lost (iv) or a goal missed")
    add_rendering_arguments(p)  # (iv) only
    p.set_defaults(func=run)
    return p


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label, self.enabled, self._last = label, enabled and sys.stderr is not None, -1

    def __call__(self, frac: float) -> None:
        if not self.enabled:
            return
        pct = int(100 * min(max(frac, 0.0), 1.0))
        if pct == self._last:
            return
        self._last = pct
        bar = "#" * (pct // 4) + "-" * (25 - pct // 4)
        sys.stderr.write(f"\r{self.label} [{bar}] {pct:3d}%")
        if pct == 100:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _table(result: dict) -> str:
    rows = []
    for k, v in result.items():
        if isinstance(v, dict):
            continue
        if k == "failures":
            continue  # printed to stderr, one line each
        if isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x) for x in v) + "]"
        elif isinstance(v, float):
            v = f"{v:.4g}"
        rows.append(f"  {k:<34} {v}")
    return "\n".join(rows)


def _check_args(args: argparse.Namespace) -> None:
    """Refuse bad flags before any work (exit 2, docs/cli.md)."""
    check_robots(args.robots)
    positive("--duration", args.duration, unit="s")
    hold = getattr(args, "hold", 0.0)
    if not (math.isfinite(hold) and 0.0 <= hold <= MAX_HOLD_S):
        raise ConfigError("--hold", hold, f"0..{MAX_HOLD_S:g} s")
    if hold and args.name != "iv":
        raise ConfigError("--hold", hold, "with experiment iv only (the scripted operator)")
    if args.viewer and args.name == "iv":
        raise ConfigError("--viewer", True, "with experiments i, ii, iii only ((iv) has "
                          "no viewer; leave --viewer out)")
    if check_finger_stiffness(getattr(args, "finger_stiffness", None)):
        raise ConfigError("--finger-stiffness", args.finger_stiffness, "50..10000 N/m")
    args.out = output_dir("--out", args.out)  # absolute, resolved once


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    if args.name == "iv":
        return _run_iv(args)
    from host.experiments.runner import run_experiment  # deferred: MuJoCo, matplotlib

    cfg = ExperimentConfig(
        name=args.name, n_robots=args.robots, seed=args.seed, noise=not args.no_noise,
        duration=args.duration, viewer=args.viewer,
    )
    progress = _Progress(f"experiment {args.name} N={args.robots}", not args.no_progress)
    t0 = time.perf_counter()
    result = run_experiment(cfg, out_dir=args.out, progress=progress)
    result.pop("_series", None)
    result["wall_time_s"] = round(time.perf_counter() - t0, 3)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"experiment_{args.name}_n{args.robots}.json").write_text(
        json.dumps(result, indent=2) + "\n")
    if args.json:
        print(json.dumps(result))
    else:
        print(f"experiment ({args.name}), N = {args.robots}, seed {args.seed}, "
              f"noise {'off' if args.no_noise else 'on'}")
        print(_table(result))
        print("  goals: " + ", ".join(f"{k}={'ok' if ok else 'MISSED'}"
                                      for k, ok in result["goals"].items()))
    return report_failures(f"experiment ({args.name}) N={args.robots}", result["failures"],
                           getattr(args, "check", False))


def _progress_line(p: Progress) -> None:
    ff = " ".join(f"{k}={v:4.2f}" for k, v in p.finger_forces_n.items())
    sys.stderr.write(f"\r t={p.t:5.1f}s {p.phase:<8} squeeze={p.squeeze_n:5.1f} N "
                     f"fingers[N]: {ff} object dz={1000 * p.object_z:5.1f} mm   ")
    sys.stderr.flush()


def _run_iv(args: argparse.Namespace) -> int:
    """``experiment iv``: print a table, or one JSON object with ``--json``."""
    show = not args.no_progress and sys.stderr is not None
    res = run_pick_and_place(
        PickPlaceConfig(n_robots=args.robots, out_dir=Path(args.out), seed=args.seed,
                        noise=not args.no_noise,
                        session_overrides={"duration_s": args.duration} if args.duration
                        else {},
                        finger_stiffness=getattr(args, "finger_stiffness", None),
                        rendering=getattr(args, "rendering", "force"),
                        hold_s=args.hold),
        PickPlaceHooks(progress=_progress_line if show else None))
    if show:
        sys.stderr.write("\n")
    m: dict[str, Any] = clean(res.metrics)
    if args.json:
        print(json.dumps(m))
    else:
        print(f"experiment (iv), N = {args.robots}, seed {args.seed}: "
              f"{res.metrics['wall_time_s']:.1f} s wall")
        print(_table(m))
        print("  goals: " + ", ".join(f"{k}={'ok' if ok else 'MISSED'}"
                                      for k, ok in m.get("goals", {}).items()))
        print(f"  haptic: {m.get('haptic', '')}")
        print(f"  {felt_truth.summary_line(m)}")
    return report_failures(f"experiment (iv) N={args.robots}", m["failures"], args.check)
