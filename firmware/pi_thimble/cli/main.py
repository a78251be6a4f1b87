"""`pi-thimble` (the dispatcher): run, check, calibrate, inspect and benchmark one thimble device.

    pi-thimble run        [--config PATH] [--hardware pi|emulated] [zenoh flags]
    pi-thimble check      [--config PATH] [--hardware pi|emulated] [--json]
    pi-thimble calibrate  [--config PATH] [--weights 0.5,1,2,5] [--non-interactive] [--output P]
    pi-thimble info       [--config PATH] [--remote [zenoh flags]] [--json]
    pi-thimble bench      --hardware emulated [--seconds S] [--rate HZ] [--thimbles N] [--json]
    pi-thimble jog        [--config PATH] (--pose A,B,D | --pulses P1,P2,P3 | --interactive)
    pi-thimble trim       --config PATH [--thimble ID] [--non-interactive] [--dry-run]

Each subcommand lives in its own module under ``pi_thimble.cli`` and exposes
``register(subparsers) -> argparse.ArgumentParser`` (which sets ``func`` on its parser);
``pi_thimble.cli.common`` holds what they share.

Exit codes: 0 success, 1 a check/operation failed, 2 a configuration error.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from pi_thimble import __version__
from pi_thimble.cli import bench, calibrate, check, info, jog, run, trim
from pi_thimble.cli.common import Subcommands, add_verbose_everywhere, run_command

log = logging.getLogger(__name__)

#: Each subcommand's ``register``, in the order ``--help`` lists them.
SUBCOMMANDS: tuple[Callable[[Subcommands], argparse.ArgumentParser], ...] = (
    run.register, check.register, calibrate.register, jog.register, trim.register,
    info.register, bench.register,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pi-thimble",
        description="The wearable fingertip thimble's device service (Raspberry Pi): FSR 400 "
        "force sensing, three-servo platform, Zenoh/serial/CAN links, watchdog and limits.",
        epilog="Exit codes: 0 the command did what it said, 1 a failure at run time, 2 a usage "
        "or configuration error. Docs: docs/device.md, docs/cli.md.",
    )
    p.add_argument("--version", action="version", version=f"pi-thimble {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv debug)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in SUBCOMMANDS:
        register(sub)
    add_verbose_everywhere(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2) if args.command != "run" else \
        logging.INFO - 10 * min(args.verbose, 1)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # one exit-code rule (docs/cli.md): 2 usage/config, 1 run-time failure; no traceback
    return run_command(f"pi-thimble {args.command}", lambda: args.func(args),
                       verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
