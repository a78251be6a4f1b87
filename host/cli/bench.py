"""`thimble-host bench control`: how long one control step (and one 1 kHz tick) takes.

``thimble-host bench control --robots 2,4,8,16 --json`` prints one JSON object:
- ``robots``: the team sizes N;
- ``control_step_us_median``: median wall time of ``TeamController.step`` [µs] on random but
  physically sensible observations (redundant 7-joint arms: full-rank Jacobians of LWR-like
  magnitude, SPD joint inertias, gravity-like bias, noisy wrenches, a rigid grasp);
- ``control_step_full_us_median``: the same with every output read (the lazy wrench maps
  (12), (16) of the control and measured wrenches, and the energies);
- ``reference_step_us_median``: median wall time of ``ReferenceIntegrator.step`` with a new
  command (cooperative twist and relative velocities) each step, as the 1 kHz loop calls it;
- ``tick_us_median``: median of one full tick on the MuJoCo team (``sim.team``): observe,
  control step, apply, physics for one 1 ms control period; ``realtime_factor`` = 1 ms / tick.
  ``null`` where the MuJoCo team cannot be built (the reason is in ``notes``);
- ``ratio_to_first``: each N's control step time over the first N's, measured in the same run
  (how the step scales with the team; machine-independent, unlike the times themselves).
  Ticks exist only for the MuJoCo team's sizes 2..8; larger N get ``null`` and a note.
The machine is shared; medians over many steps keep the figures meaningful but noisy.

``thimble-host bench latency [--seconds S] [--rate HZ] [--connect ENDPOINT] [--json]``: state
and command latency against a raw Zenoh round trip (:mod:`host.ops.bench_latency`,
docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
from pathlib import Path

import numpy as np
from pi_thimble.cli.common import ProgressTicker, positive
from pi_thimble.errors import ConfigError

from host.cli.common import ROBOTS_MAX, input_file
from host.ops.bench_control import time_control, time_reference, time_ticks
from host.ops.bench_latency import (
    LatencyBenchError,
    best_of,
    format_table,
    run_latency,
)

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("bench", help="benchmarks that print figures (control, latency)",
                       description="Benchmarks that print figures.")
    targets = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    c = targets.add_parser("control", help="time one control step and one 1 kHz tick per N")
    c.add_argument("--robots", default="2,4,8,16",
                   help="comma-separated team sizes N >= 2 (default 2,4,8,16)")
    c.add_argument("--steps", type=int, default=3000,
                   help="timed control steps per N (default 3000)")
    c.add_argument("--ticks", type=int, default=500,
                   help="timed MuJoCo ticks per N (default 500; 0 skips the MuJoCo team)")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("--seed", type=int, default=0, help="seed of the random observations")
    c.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    c.set_defaults(func=run_control)
    ses = targets.add_parser(
        "session", help="the real session (emulated thimbles, recording), paced and flat out: "
        "time per stage and control period, loop duty, real-time factor",
        description="Run the whole (iv) system per team size N, paced to the wall clock and "
        "flat out, and print where the loop's time goes (docs/benchmarks.md).")
    ses.add_argument("--robots", default="2,4,6,8", help="comma-separated N, 2..8 "
                     "(default 2,4,6,8)")
    ses.add_argument("--duration", type=float, default=None, metavar="S",
                     help="session time per run [s] (default: the whole pick and place)")
    ses.add_argument("--only", choices=("paced", "flat"), default=None,
                     help="run only the paced or only the flat-out sessions")
    ses.add_argument("--seed", type=int, default=0, help="noise, tremor and finger seed")
    ses.add_argument("--out", type=Path, default=None,
                     help="keep the recordings here (default: a temporary folder)")
    ses.add_argument("--ros2", action="store_true",
                     help="run each session again with --ros2 (published on ROS 2 by a node "
                     "in its own process), one after the other")
    ses.add_argument("--json", action="store_true", help="print one JSON object")
    ses.set_defaults(func=run_session_bench)
    lat = targets.add_parser(
        "latency", help="state and command latency against a raw Zenoh round trip",
        description="Start the device service over the emulator in its own process (or use "
                    "one running `python -m pi_thimble.latency` at --connect) and measure "
                    "state latency (FSR sample -> host), command latency (host send -> servo "
                    "chip write) and a raw Zenoh ping-pong between the same two processes. "
                    "The Zenoh and TLS flags are those of every command: --connect ENDPOINT "
                    "(one) is a device already running `python -m pi_thimble.latency --listen "
                    "ENDPOINT` (its clock offset is then estimated), reached over plain TCP or, "
                    "with --tls-dir, mutual TLS; without --connect the device runs here on a "
                    "free loopback port. "
                    "Exit 0 when it ran (missed goals are printed; with --check exit 1), 1 when "
                    "it could not run, 2 for bad arguments.")
    lat.add_argument("--seconds", type=float, default=10.0,
                     help="measured time [s] (default 10; the max goal asks for 600)")
    lat.add_argument("--rate", type=float, default=100.0,
                     help="device loop rate and command rate [Hz] (default 100)")
    lat.add_argument("--hardware", choices=("emulated", "pi"), default="emulated",
                     help="backend of the device started here (default emulated)")
    lat.add_argument("--config", default=None, help="device config TOML for the device "
                     "started here (default: the shipped one)")
    lat.add_argument("--prefix", default="bench", help="Zenoh key prefix (default bench)")
    lat.add_argument("--device-id", type=int, default=1, help="device id (default 1)")
    lat.add_argument("--realtime-priority", "--realtime", dest="realtime", type=int, default=0,
                     metavar="PRIO",
                     help="run both processes (every thread) under SCHED_FIFO PRIO, 1..90 "
                          "(default 0: normal scheduling; the same flag as `pi-thimble bench`)")
    lat.add_argument("--check", action="store_true",
                     help="exit 1 when a goal is missed (default: print the goals, exit 0)")
    lat.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    lat.add_argument("--repeat", type=int, default=1, metavar="N",
                     help="run N times; report the best run (smallest worse p99) and the "
                          "spread of every figure over the runs (default 1)")
    lat.add_argument("--json", action="store_true", help="print one JSON object")
    # the Zenoh and TLS flags of every other command: --connect ENDPOINT is a device already
    # running `python -m pi_thimble.latency --listen ENDPOINT` (its clock offset is estimated);
    # without it the device runs here on a free loopback port (plain TCP)
    from pi_thimble.zenoh_config import add_zenoh_arguments  # deferred: light CLI start-up

    add_zenoh_arguments(lat)
    lat.set_defaults(func=run_latency_cmd)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    return p


def run_control(args: argparse.Namespace) -> int:
    try:
        robots = [int(x) for x in str(args.robots).split(",") if x.strip()]
    except ValueError:
        print(f"--robots {args.robots!r}: allowed a comma-separated list of integers >= 2",
              file=sys.stderr)
        return 2
    if not robots or any(n < 2 for n in robots):
        raise ConfigError("--robots", args.robots, "comma-separated integers >= 2")
    if args.steps < 10:
        raise ConfigError("--steps", args.steps, "an integer >= 10")
    if args.ticks < 0:
        raise ConfigError("--ticks", args.ticks, "an integer >= 0 (0 skips the MuJoCo team)")
    rng = np.random.default_rng(args.seed)
    lean, full, refs, ticks, rtf, notes = [], [], [], [], [], []
    show = not args.no_progress and sys.stderr is not None
    for i, n in enumerate(robots):
        if show:
            print(f"bench control: N = {n} ({i + 1} of {len(robots)})", file=sys.stderr,
                  flush=True)
        a, b = time_control(n, args.steps, rng)
        lean.append(round(a, 1))
        full.append(round(b, 1))
        refs.append(round(time_reference(n, args.steps,
                                         np.random.default_rng(args.seed + n)), 1))
        t: float | None
        f: float | None
        note: str | None
        if args.ticks > 0 and n > ROBOTS_MAX:
            t, f, note = None, None, (f"no MuJoCo tick: the simulated team has 2..{ROBOTS_MAX} "
                                      "arms")
        elif args.ticks > 0:
            t, f, note = time_ticks(n, args.ticks)
        else:
            t, f, note = None, None, "MuJoCo ticks skipped (--ticks 0)"
        ticks.append(None if t is None else round(t, 1))
        rtf.append(None if f is None else round(f, 3))
        if note:
            notes.append(f"N={n}: {note}")
    # figures and same-run ratios only: a fixed µs limit would depend on the machine
    ratio = [round(x / lean[0], 2) if lean[0] > 0 else None for x in lean]
    result = {
        "robots": robots,
        "control_step_us_median": lean,
        "control_step_full_us_median": full,
        "reference_step_us_median": refs,
        "tick_us_median": ticks,
        "realtime_factor": rtf,
        "ratio_to_first": ratio,
        "notes": notes,
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "cpus": _cpus()},
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{'N':>4} {'step µs':>9} {'full µs':>9} {'ref µs':>8} {'tick µs':>9} "
              f"{'RT factor':>10} {f'step / N={robots[0]}':>12}")
        for i, n in enumerate(robots):
            t_s = "-" if ticks[i] is None else f"{ticks[i]:.1f}"
            f_s = "-" if rtf[i] is None else f"{rtf[i]:.2f}"
            r = "-" if ratio[i] is None else f"{ratio[i]:.2f}"
            print(f"{n:>4} {lean[i]:>9.1f} {full[i]:>9.1f} {refs[i]:>8.1f} {t_s:>9} {f_s:>10} "
                  f"{r:>12}")
        for note in notes:
            print(f"note: {note}")
    return 0


def _latency_zenoh(args: argparse.Namespace) -> tuple[str | None, object]:
    """The device endpoint (--connect: one) and the host's session config from the Zenoh
    flags (None: the benchmark's own loopback session with its local device)."""
    from pi_thimble.errors import ConfigError  # deferred: the CLI's start-up stays light

    from host.bridge.zenoh_args import uses_tls, zenoh_config  # deferred: as above

    connect = args.connect or []
    if len(connect) > 1:
        raise ConfigError("--connect", connect, "one endpoint: the device under test")
    if not connect:
        if uses_tls(args) or args.listen or args.zenoh_config:
            raise ConfigError("--connect", None, "an endpoint with --tls-*, --listen or "
                              "--zenoh-config (the local device runs on plain loopback)")
        return None, None
    return connect[0], zenoh_config(args)


def run_latency_cmd(args: argparse.Namespace) -> int:
    """`bench latency`: 0 when it ran (with --check: and met its goals), 1 when it could not
    run (or --check and a goal missed), 2 for bad arguments."""
    positive("--seconds", args.seconds, unit="s")
    if not 1.0 <= args.rate <= 500.0:
        raise ConfigError("--rate", args.rate, "1..500 Hz")
    if args.repeat < 1:
        raise ConfigError("--repeat", args.repeat, "an integer >= 1")
    if not 0 <= args.realtime <= 90:
        raise ConfigError("--realtime-priority", args.realtime, "0..90 (0: normal scheduling)")
    if not 0 <= args.device_id <= 0xFFFF:
        raise ConfigError("--device-id", args.device_id, "an integer 0..65535")
    if args.config is not None:
        input_file("--config", args.config, "a device config TOML")
    connect, zconf = _latency_zenoh(args)
    runs = []
    try:
        for k in range(args.repeat):
            label = "bench latency" + (f" run {k + 1}/{args.repeat}" if args.repeat > 1 else "")
            with ProgressTicker(label, args.seconds, enabled=not args.no_progress,
                                every=5.0):
                runs.append(run_latency(args.seconds, args.rate, connect=connect,
                                        zenoh_conf=zconf,
                                        hardware=args.hardware, config=args.config,
                                        prefix=args.prefix, device_id=args.device_id,
                                        realtime=args.realtime))
    except LatencyBenchError as exc:
        print(f"thimble-host bench latency: {exc}", file=sys.stderr)
        return 1
    r = best_of(runs)
    if args.json:
        print(json.dumps(_finite_or_null(r), allow_nan=False))
    else:
        print(format_table(r))
    missed = [k for k, v in r.get("goals", {}).items() if v is False and k != "all_met"
              and k != "max_goal_run_long_enough"]
    if args.check and missed:
        print(f"thimble-host bench latency: goals missed: {', '.join(missed)}", file=sys.stderr)
        return 1
    return 0


def _finite_or_null(x: object) -> object:
    """NaN / ±inf → None (null) everywhere in a JSON-bound structure (a stage without
    samples, e.g. the ADC conversion stamp on a Pi, has no figures)."""
    if isinstance(x, float):
        return x if x == x and x not in (float("inf"), float("-inf")) else None
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_null(v) for v in x]
    return x


def _cpus() -> int | None:
    import os

    return os.cpu_count()


def run_session_bench(args: argparse.Namespace) -> int:
    """`bench session`: 0 when it ran (the figures printed), 2 for bad arguments."""
    from host.ops.bench_session import bench_session  # deferred: the whole session stack

    try:
        robots = [int(x) for x in str(args.robots).split(",") if x.strip()]
    except ValueError:
        robots = []
    if not robots or any(not 2 <= n <= ROBOTS_MAX for n in robots):
        raise ConfigError("--robots", args.robots, f"comma-separated integers 2..{ROBOTS_MAX}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", args.duration, "a number of seconds > 0")
    r = bench_session(robots, paced=args.only != "flat", flat=args.only != "paced",
                      duration=args.duration, seed=args.seed, out_dir=args.out,
                      ros2=args.ros2)
    if args.json:
        print(json.dumps(_finite_or_null(r), allow_nan=False))
        return 0
    cols = ("team", "law", "mappings", "thimble_io", "operator", "recording", "live_view",
            "other")
    print(f"{'N':>2} {'mode':<11} {'RT':>5} {'duty50':>6} {'duty99':>6} {'late':>4} "
          + " ".join(f"{c[:9]:>9}" for c in cols) + f" {'book/core':>9}")
    for x in r["runs"]:
        us = x["stages_us_per_control_period"]
        mode = ("paced" if x["paced"] else "flat") + (" ros2" if x.get("ros2") else "")
        print(f"{x['robots']:>2} {mode:<11} "
              f"{x['realtime_factor']:>5.2f} {x['duty_p50']:>6.2f} {x['duty_p99']:>6.2f} "
              f"{x['late_ticks']:>4} " + " ".join(f"{us.get(c, 0.0):>9.1f}" for c in cols)
              + f" {x['bookkeeping_over_team_and_law']:>9.3f}")
    print("stages: µs per 1 ms control period; book/core: everything but team and law over "
          f"team + law; machine {r['machine']}")
    return 0
