"""`pi-thimble bench`: the real device loop over the emulator, measured (pi_thimble.bench); with
``--thimbles N`` the multi-thimble service (pi_thimble.bench_multi)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from pi_thimble.bench import run_bench
from pi_thimble.bench_multi import run_bench_multi
from pi_thimble.cli.common import (
    ProgressTicker,
    Subcommands,
    add_config_arguments,
    load_config,
    positive,
)
from pi_thimble.errors import ConfigError

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "bench", help="benchmark the real device loop over the emulator; print figures",
        description="Run the real device loop over the emulator with a Zenoh peer in a second "
        "process sending commands at the loop rate; print period jitter p50/p99 [µs], overruns "
        "and the service process's CPU use [% of one core].")
    add_config_arguments(sp)
    sp.add_argument("--seconds", type=float, default=10.0, help="duration [s] (default 10)")
    sp.add_argument("--rate", type=float, default=100.0, help="loop rate [Hz] (default 100)")
    sp.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                    help="SCHED_FIFO priority for the loop thread (default: the config's "
                    "rates.realtime_priority; 0 = off)")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.add_argument("--thimbles", type=int, default=None, metavar="N",  # one-Pi rig
                    help="measure the multi-thimble service: the Zenoh floor (N links), one "
                    "thimble, then N thimbles on shared emulated chips, in one run; prints "
                    "cpu_ratio_two_to_one, cpu_ratio_to_zenoh_floor, overruns, jitter p99")
    sp.add_argument("--check", action="store_true",
                    help="exit 1 when the loop overran, its watchdog tripped or no command "
                    "was applied (default: print the figures, exit 0)")
    sp.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    sp.set_defaults(func=run)
    return sp


def run(args: argparse.Namespace) -> int:
    """Print the figures; exit 1 only under ``--check`` with a problem."""
    positive("--seconds", args.seconds, unit="s")
    if not 1.0 <= args.rate <= 1000.0:
        raise ConfigError("--rate", args.rate, "1..1000 Hz")
    if args.realtime_priority is not None and not 0 <= args.realtime_priority <= 90:
        raise ConfigError("--realtime-priority", args.realtime_priority, "0..90 (0: off)")
    if args.thimbles is not None:
        return _bench_multi(args)
    load_config(args)  # a bad --config is refused here (exit 2), before the bench starts
    with ProgressTicker("pi-thimble bench", args.seconds, enabled=not args.no_progress,
                        every=5.0):
        result = run_bench(config_path=args.config, hardware=args.hardware,
                           seconds=args.seconds, rate_hz=args.rate,
                           realtime_priority=args.realtime_priority)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:24s} {v}")
    problems = [f"{k} = {result[k]}" for k in ("overruns", "watchdog_trips")
                if result.get(k)]
    if not result.get("commands_applied"):
        problems.append("no command applied")
    if args.check and problems:
        print(f"pi-thimble bench: check failed: {', '.join(problems)}", file=sys.stderr)
        return 1
    return 0


def _bench_multi(args: argparse.Namespace) -> int:
    """One-Pi rig: ``--thimbles N`` measures the multi-thimble service."""
    if args.hardware not in (None, "emulated") or not 2 <= args.thimbles <= 5:
        raise ConfigError("--thimbles", args.thimbles,
                          "2..5 with --hardware emulated (one PCA9685: five groups of 3)")
    rt = args.realtime_priority if args.realtime_priority is not None else 0
    with ProgressTicker("pi-thimble bench", 3 * args.seconds, enabled=not args.no_progress,
                        every=5.0):
        result = run_bench_multi(args.thimbles, seconds=args.seconds, rate_hz=args.rate,
                                 realtime_priority=rt)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            if not isinstance(v, dict):
                print(f"{k:28s} {v}")
    return 0
