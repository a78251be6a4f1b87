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
import time

import numpy as np

from host.controller import quaternion as quat
from host.controller.team_controller import Gains, TeamController
from host.team.interface import TeamObservation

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
    lat = targets.add_parser(
        "latency", help="state and command latency against a raw Zenoh round trip",
        description="Start the device service over the emulator in its own process (or use "
                    "one running `python -m pi_thimble.latency` at --connect) and measure "
                    "state latency (FSR sample -> host), command latency (host send -> servo "
                    "chip write) and a raw Zenoh ping-pong between the same two processes. "
                    "Exit 0 when it ran (missed goals are printed; with --check exit 1), 1 when "
                    "it could not run, 2 for bad arguments.")
    lat.add_argument("--seconds", type=float, default=10.0,
                     help="measured time [s] (default 10; the max goal asks for 600)")
    lat.add_argument("--rate", type=float, default=100.0,
                     help="device loop rate and command rate [Hz] (default 100)")
    lat.add_argument("--connect", default=None, metavar="ENDPOINT",
                     help="a device already running `python -m pi_thimble.latency --listen "
                          "ENDPOINT` (e.g. tcp/<pi>:7447); its clock offset is estimated. "
                          "Default: start one over the emulator on a free loopback port")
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
    lat.set_defaults(func=run_latency_cmd)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    return p


def random_observation(n: int, rng: np.random.Generator, t: float = 0.0) -> TeamObservation:
    """A physically sensible random team state: N arms around a 0.3 m object at 0.6 m height,
    pads facing the centre, Jacobians of LWR-like size (links ~0.4 m), SPD joint inertias."""
    ang = 2 * np.pi * np.arange(n) / n
    p = np.stack([0.15 * np.cos(ang), 0.15 * np.sin(ang), np.full(n, 0.6)], axis=1)
    p += rng.normal(scale=0.002, size=p.shape)
    q_ee = quat.from_rotvec(np.stack([np.zeros(n), np.full(n, np.pi / 2), ang], axis=1)
                            + rng.normal(scale=0.01, size=(n, 3)))
    J = np.zeros((n, 6, 7))
    Mq = np.zeros((n, 7, 7))
    for i in range(n):
        while True:
            Ji = np.vstack([rng.normal(scale=0.4, size=(3, 7)), rng.normal(scale=0.8, size=(3, 7))])
            if np.linalg.svd(Ji, compute_uv=False)[-1] > 0.05:
                break
        J[i] = Ji
        a = rng.normal(scale=0.3, size=(7, 7))
        Mq[i] = a @ a.T + np.diag([2.0, 2.0, 1.0, 0.8, 0.3, 0.2, 0.05])
    dq = rng.normal(scale=0.05, size=(n, 7))
    v = np.einsum("nij,nj->ni", J, dq)
    bias = rng.normal(scale=5.0, size=(n, 7))
    h_m = rng.normal(scale=1.0, size=(n, 6))
    return TeamObservation(t=t, q=rng.normal(scale=0.5, size=(n, 7)), dq=dq, p=p,
                           quat=quat.normalize(q_ee), v=v, J=J, Mq=Mq, bias=bias, h_m=h_m)


def _time_control(n: int, steps: int, rng: np.random.Generator) -> tuple[float, float]:
    ctl = TeamController(n, Gains())
    obs = random_observation(n, rng)
    ref = ctl.latch(obs)
    # a handful of distinct observations, cycled (no allocation in the timed loop)
    pool = []
    for k in range(8):
        o = random_observation(n, np.random.default_rng(k + 17 * n), t=0.0)
        o.p, o.quat = obs.p + rng.normal(scale=1e-3, size=obs.p.shape), obs.quat
        pool.append(o)
    t_sim = 0.0
    for k in range(200):  # warm-up
        t_sim += 1e-3
        o = pool[k % 8]
        o.t = t_sim
        ctl.step(o, ref)
    lean = np.empty(steps)
    full = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        t_sim += 1e-3
        o = pool[k % 8]
        o.t = t_sim
        t0 = clock()
        out = ctl.step(o, ref)
        t1 = clock()
        _ = (out.h_c, out.h_r_m, out.energy)
        t2 = clock()
        lean[k] = t1 - t0
        full[k] = t2 - t0
    return float(np.median(lean) * 1e6), float(np.median(full) * 1e6)


def _time_reference(n: int, steps: int, rng: np.random.Generator) -> float:
    """Median of ``ReferenceIntegrator.step(dt, v_c_d, v_r_d)`` [µs] (a new command per step,
    a turning object so that the relative positions are carried)."""
    ctl = TeamController(n, Gains())
    integ = ctl.integrator(ctl.latch(random_observation(n, rng)))
    v_c = np.array([0.01, -0.02, 0.005, 0.05, -0.1, 0.2])
    v_r = np.zeros((n - 1, 6))
    v_r[:, :3] = rng.normal(scale=0.01, size=(n - 1, 3))
    dts = np.empty(steps)
    clock = time.perf_counter
    for k in range(100 + steps):
        t0 = clock()
        integ.step(1e-3, v_c, v_r)
        t1 = clock()
        if k >= 100:
            dts[k - 100] = t1 - t0
    return float(np.median(dts) * 1e6)


def _time_ticks(n: int, ticks: int) -> tuple[float | None, float | None, str | None]:
    try:
        from sim.team.mujoco_team import MujocoTeam, SensorNoise
    except ImportError as exc:
        return None, None, f"sim.team not importable: {exc}"
    try:
        team = MujocoTeam(n_robots=n, control_dt=1e-3, noise=SensorNoise.off())
    except Exception as exc:  # noqa: BLE001 - reported, not hidden
        return None, None, f"MujocoTeam(n_robots={n}) failed: {type(exc).__name__}: {exc}"
    try:
        ctl = TeamController(n, Gains())
        obs = team.observe()
        ref = ctl.latch(obs)
        clock = time.perf_counter
        dts = np.empty(ticks)
        for k in range(50 + ticks):
            t0 = clock()
            obs = team.observe()
            out = ctl.step(obs, ref)
            team.apply(out.tau)
            team.step()
            if k >= 50:
                dts[k - 50] = clock() - t0
        tick = float(np.median(dts) * 1e6)
        return tick, float(team.dt * 1e6 / tick), None
    finally:
        close = getattr(team, "close", None)
        if close is not None:
            close()


def run_control(args: argparse.Namespace) -> int:
    try:
        robots = [int(x) for x in str(args.robots).split(",") if x.strip()]
    except ValueError:
        print(f"--robots {args.robots!r}: allowed a comma-separated list of integers >= 2",
              file=sys.stderr)
        return 2
    from pi_thimble.errors import ConfigError

    from host.cli.common import ROBOTS_MAX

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
        a, b = _time_control(n, args.steps, rng)
        lean.append(round(a, 1))
        full.append(round(b, 1))
        refs.append(round(_time_reference(n, args.steps, np.random.default_rng(args.seed + n)), 1))
        t: float | None
        f: float | None
        note: str | None
        if args.ticks > 0 and n > ROBOTS_MAX:
            t, f, note = None, None, (f"no MuJoCo tick: the simulated team has 2..{ROBOTS_MAX} "
                                      "arms")
        elif args.ticks > 0:
            t, f, note = _time_ticks(n, args.ticks)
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


def run_latency_cmd(args: argparse.Namespace) -> int:
    """`bench latency`: 0 when it ran (with --check: and met its goals), 1 when it could not
    run (or --check and a goal missed), 2 for bad arguments."""
    from pi_thimble.cli.common import ProgressTicker, positive
    from pi_thimble.errors import ConfigError

    from host.ops.bench_latency import (
        LatencyBenchError,
        best_of,
        format_table,
        run_latency,
    )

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
        from host.cli.common import input_file

        input_file("--config", args.config, "a device config TOML")
    runs = []
    try:
        for k in range(args.repeat):
            label = "bench latency" + (f" run {k + 1}/{args.repeat}" if args.repeat > 1 else "")
            with ProgressTicker(label, args.seconds, enabled=not args.no_progress,
                                every=5.0):
                runs.append(run_latency(args.seconds, args.rate, connect=args.connect,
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
