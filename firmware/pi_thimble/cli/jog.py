"""`pi-thimble jog`: move one thimble's platform to a test pose or pulses, through the limits
(pi_thimble.builder, docs/build.md)."""

from __future__ import annotations

import argparse
import logging

from pi_thimble.cli.common import Subcommands, add_config_arguments, load_config

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``jog`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "jog", help="move the platform to a test pose or pulses (through the limits)",
        description="Move one thimble's platform to a pose (alpha, beta [rad], d [m]) or three "
        "servo pulses [µs], through the device's limits, hold it, then go back to the safe "
        "pose and release the servos. Stop the service first. docs/build.md.")
    add_config_arguments(sp)
    sp.add_argument("--pose", default=None, metavar="A,B,D", help="alpha,beta [rad], d [m]")
    sp.add_argument("--pulses", default=None, metavar="P1,P2,P3", help="servo pulses [µs]")
    sp.add_argument("--hold", type=float, default=2.0, help="hold time [s] (default 2)")
    sp.add_argument("--interactive", action="store_true",
                    help="read 'pose A B D', 'pulses P1 P2 P3', 'safe', 'quit' from stdin")
    sp.set_defaults(func=run)
    return sp


def run(args: argparse.Namespace) -> int:
    from pi_thimble import builder  # numpy: deferred so that --help stays light

    return builder.cmd_jog(load_config(args), args)
