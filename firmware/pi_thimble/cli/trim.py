"""`pi-thimble trim`: find each servo's centre pulse and direction and save them into the
config (pi_thimble.builder, docs/build.md)."""

from __future__ import annotations

import argparse
import logging

from pi_thimble.cli.common import Subcommands, add_config_arguments, load_config

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``trim`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "trim", help="find each servo's centre pulse and direction; save them to the config",
        description="For each servo: step the pulse until the horn sits at its mark (Enter "
        "accepts), then answer whether a larger pulse winds the wire in; geometry.center_us "
        "and geometry.direction are written into --config (the old file kept as a timestamped "
        ".bak). With the emulator, --non-interactive reads the emulated horns. docs/build.md.")
    add_config_arguments(sp)
    sp.add_argument("--non-interactive", action="store_true",
                    help="no prompts (emulator only: it reads the emulated horns)")
    sp.add_argument("--dry-run", action="store_true", help="print the trim, do not save it")
    sp.set_defaults(func=run)
    return sp


def run(args: argparse.Namespace) -> int:
    from pi_thimble import builder  # numpy: deferred so that --help stays light

    return builder.cmd_trim(load_config(args), args, args.config)
