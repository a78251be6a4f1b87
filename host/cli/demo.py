"""`thimble-host demo`: the whole system on one machine, with the embedded defaults.

Two emulated thimble device services (thumb = id 1, index = id 2), each the real
``pi_thimble`` service in its own process over the chip emulators, Zenoh peer-to-peer on
127.0.0.1 (explicit free ports, multicast scouting off); the host with a two-arm MuJoCo team
and the scripted pick-and-place operator; a live progress line on stderr; at the end a summary
table and a report folder ``out/demo-<timestamp>/`` with the figures (PNG), the metrics (JSON),
the recording (MCAP, opens in Foxglove Studio) and the device services' logs. Everything that
went wrong (a drop, an uneven grasp, lost real time, a missed goal, lost data) is printed to
stderr as ``FAILED: ...``; lost data always exits 1, the rest with ``--check``.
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

from host.cli.common import add_view_arguments, check_robots, open_view, output_dir, positive
from host.controller.rendering import add_rendering_arguments, check_finger_stiffness
from host.experiments import felt_truth
from host.experiments.iv import MAX_HOLD_S, PickPlaceConfig, PickPlaceHooks, run_pick_and_place
from host.experiments.latency_report import format_stages
from host.experiments.outcome import clean, report_failures
from host.experiments.session_report import PAPER_IV
from host.ros2.options import add_ros2_arguments, check_domain, tap_factory
from host.session.loop import Progress
from host.session.runner import recording_failure


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "demo", help="run the full simulated session: emulated thimbles, scripted operator, "
        "two-arm team",
        description="The full simulated teleoperation session: two emulated thimble services "
        "over Zenoh on loopback, the scripted operator's pick and place, the robot team; "
        "writes a report folder (figures, metrics, recording).")
    p.add_argument("--out", type=Path, default=None,
                   help="report folder (default out/demo-<timestamp>/)")
    p.add_argument("--robots", type=int, default=2, help="number of arms N, 2..8 (default 2)")
    p.add_argument("--seed", type=int, default=0, help="noise and tremor seed (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no live progress line")
    add_rendering_arguments(p)
    p.add_argument("--json", action="store_true",
                   help="print the metrics and the session summary as one JSON object")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop the session after S seconds (default: when the pick and place "
                   "is done)")
    p.add_argument("--hold", type=float, default=0.0, metavar="S",
                   help="the scripted operator holds the lifted object still, squeezing, S "
                   "seconds longer at the top of the lift before carrying it (default 0)")
    p.add_argument("--check", action="store_true",
                   help="exit 1 when the run failed: object dropped, uneven grasp, real time "
                   "lost or a goal missed (lost data exits 1 always)")
    add_view_arguments(p)
    add_ros2_arguments(p)
    p.set_defaults(func=run)
    return p


class LiveLine:
    """One progress line on stderr (phase, t, internal force, finger forces, object height)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr is not None
        self.tty = self.enabled and sys.stderr.isatty()
        self._last_phase = ""

    def __call__(self, p: Progress) -> None:
        if not self.enabled:
            return
        ff = "  ".join(f"{k} {v:4.2f} N" for k, v in p.finger_forces_n.items())
        lost = [k for k, v in p.feedback_lost.items() if v]
        flags = (" FROZEN" if p.frozen else "") + (f" LOST:{','.join(lost)}" if lost else "")
        line = (f"t {p.t:5.1f} s  {p.phase:<8}  internal {p.squeeze_n:5.1f} N  fingers: {ff}  "
                f"object +{1000 * p.object_z:5.1f} mm  rt {p.t / max(p.wall, 1e-9):4.2f}{flags}")
        if self.tty:
            sys.stderr.write("\r" + line + "\x1b[K")
        elif p.phase != self._last_phase:
            sys.stderr.write(line + "\n")
        self._last_phase = p.phase
        sys.stderr.flush()

    def end(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def summary_table(m: dict[str, Any]) -> str:
    """The end-of-demo table: measured against the paper / goal."""

    def vec(v: Any) -> str:
        return "[" + ", ".join(f"{x:+.2e}" for x in v) + "]"

    rows = [
        ("velocity error min [m/s] x,y,z", vec(m["velocity_error_min"]),
         vec(PAPER_IV["velocity_error_min"])),
        ("velocity error max [m/s] x,y,z", vec(m["velocity_error_max"]),
         vec(PAPER_IV["velocity_error_max"])),
        ("internal force mean [N]", f"{m['internal_force_mean']:.2f}", "12.1 (goal 12 ± 10 %)"),
        ("internal force std [N]", f"{m['internal_force_std']:.2f}", "goal <= 1.5"),
        ("feedback correlation", f"{m['feedback_correlation']:.3f}", "goal >= 0.9"),
        ("finger force mean (FSR) [N]", f"{m.get('finger_force_mean', float('nan')):.2f}", ""),
        ("felt force error rms [N] (manipulation)",
         f"{m.get('felt_force_error_rms', float('nan')):.3f} "
         f"({m.get('felt_force_error_rms_pct', float('nan')):.1f} %)", "goal <= 10 %"),
        ("felt force error rms, true [N]", _true_error(m), "(the emulated fingers' truth)"),
        ("estimate vs true rms [N]", _estimate_error(m), ""),
        ("thimble in SAFE while held [s]", f"{m.get('device_safe_s', float('nan')):.2f}",
         "goal 0"),
        ("rendering saturated [s]", f"{m.get('rendering_saturated_s', float('nan')):.2f}", ""),
        ("place error [m]", f"{m['place_error']:.4f}", "goal <= 0.01"),
        ("object dropped", str(m["object_dropped"]), "goal False"),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'':<{w0}}  {'measured':<{w1}}  paper / goal"]
    lines += [f"{a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows]
    return "\n".join(lines)


def _true_error(m: dict[str, Any]) -> str:
    """The true felt-force error as the table shows it (or why there is none)."""
    rms = m.get("felt_force_true_error_rms")
    if rms is None:
        return str(m.get("felt_force_truth") or "no ground truth (real device)")
    return (f"{rms:.3f} ({m['felt_force_true_error_rms_pct']:.1f} %), bias "
            f"{m['felt_force_true_bias_pct']:+.1f} %")


def _estimate_error(m: dict[str, Any]) -> str:
    rms = m.get("felt_force_estimate_error_rms")
    if rms is None:
        return "n/a"
    return (f"{rms:.3f} ({m['felt_force_estimate_error_rms_pct']:.1f} %), bias "
            f"{m['felt_force_estimate_bias_pct']:+.1f} %")


def run(args: argparse.Namespace) -> int:
    check_robots(args.robots)
    positive("--duration", args.duration, unit="s")
    if not (math.isfinite(args.hold) and 0.0 <= args.hold <= MAX_HOLD_S):
        raise ConfigError("--hold", args.hold, f"0..{MAX_HOLD_S:g} s")
    check_domain(args.ros_domain_id)
    if check_finger_stiffness(getattr(args, "finger_stiffness", None)):
        raise ConfigError("--finger-stiffness", args.finger_stiffness, "50..10000 N/m")
    # resolved once, here: everything below gets the absolute folder
    out = output_dir("--out", args.out or Path("out") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    print(f"thimble-host demo: 2 emulated thimbles (thumb, index) as device services over "
          f"Zenoh on 127.0.0.1, {args.robots} LWR arms, scripted pick and place -> {out}/",
          file=sys.stderr)
    live = LiveLine(not args.no_progress)
    t0 = time.perf_counter()
    try:
        res = run_pick_and_place(
            PickPlaceConfig(n_robots=args.robots, out_dir=out, seed=args.seed, stem="demo",
                            services_dir=out / "devices",
                            finger_stiffness=getattr(args, "finger_stiffness", None),
                            rendering=getattr(args, "rendering", "force"),
                            hold_s=args.hold, session_overrides={"duration_s": args.duration}
                            if args.duration else {}),
            PickPlaceHooks(progress=live, view_factory=(lambda team: open_view(args, team))
                           if args.view else None, tap=tap_factory(args)))
    except (RuntimeError, OSError) as exc:
        live.end()
        print(f"thimble-host demo: {exc}", file=sys.stderr)
        return 1
    live.end()
    wall = time.perf_counter() - t0
    m = res.metrics
    (out / "summary.json").write_text(json.dumps(res.summary, indent=2, default=str) + "\n")
    lost = recording_failure(res.summary)
    if args.json:
        print(json.dumps({"metrics": clean(m), "summary": clean(res.summary),
                          "report": str(out)}, default=str))
        return _exit_code(m, args.check, lost)
    print(summary_table(m))
    goals = m.get("goals", {})
    print("goals: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in goals.items()))
    print(f"haptic: {m.get('haptic', '')}")
    print(felt_truth.summary_line(m))
    print(f"wall time {wall:.1f} s (session {res.summary.get('t_end_s', 0):.1f} s, real-time "
          f"factor {res.summary.get('realtime_factor', float('nan')):.2f}); feedback lost: "
          f"{res.summary.get('feedback_lost')}; operator freezes: "
          f"{res.summary.get('operator_freezes')}")
    busy = res.summary.get("loop_busy") or {}
    print(f"loop: busy {busy.get('duty')} of each {busy.get('period_ms')} ms period on average, "
          f"{busy.get('p99_ms')} ms p99; stalled {res.summary.get('stalled_s')} s, longest "
          f"stall {res.summary.get('longest_stall_s')} s, late ticks "
          f"{res.summary.get('late_ticks')}")
    for line in format_stages(m.get("latency", {})):
        print(f"latency {line}")
    print(f"report: {out}/  (demo_velocity.png, demo_force.png, demo.json, demo.mcap, "
          "demo_<thimble>.truth.csv, summary.json, devices/*.log)")
    return _exit_code(m, args.check, lost)


def _exit_code(m: dict[str, Any], check: bool, lost: str | None) -> int:
    """Every failure of the run on stderr (the data lost among them: ``iv.failures`` lists
    it); 1 when data was lost, or with ``check`` when anything failed."""
    code = report_failures("demo", m.get("failures", []), check)
    return 1 if lost is not None else code
