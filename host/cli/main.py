"""`thimble-host`: the host's command-line tool.

Each subcommand lives in its own module under ``host.cli`` and exposes
``register(subparsers) -> argparse.ArgumentParser`` (which sets ``func`` on its parser); only
the module of the subcommand being run is imported.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from pi_thimble.cli.common import add_verbose_everywhere, run_command

from host.controller.errors import ControllerError, GainError
from host.operators.base import OperatorConfigError, OperatorError
from host.recording.recorder import RecordingError

#: (name, module, one-line help). Order is the order shown in --help.
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("demo", "host.cli.demo",
     "run the full simulated session: emulated thimbles, scripted operator, two-arm team"),
    ("run", "host.cli.run",
     "run a teleoperation session (operator, team, thimbles)"),
    ("experiment", "host.cli.experiment",
     "run one of the paper's experiments (i, ii, iii, iv) and write figures and metrics"),
    ("bench", "host.cli.bench", "benchmarks that print figures (control, ...)"),
    ("ros2", "host.cli.ros2",
     "the thimbles on ROS 2: a haptic device for a lab's robot, and its latency benchmark"),
    ("export", "host.cli.export",
     "export a session recording as a rosbag2 bag or a LeRobot dataset"),
    ("devices", "host.cli.devices", "list the thimbles seen on Zenoh"),
    ("bridge", "host.cli.bridge",
     "make a thimble on a serial port or CAN bus appear on Zenoh"),
    ("replay", "host.cli.replay", "play a session recording back into figures"),
    ("router", "host.cli.router",
     "run a Zenoh router, for networks where the host and thimbles cannot reach each other"),
    ("deploy", "host.cli.deploy",
     "install or update pi-thimble on a Raspberry Pi over SSH and check it comes alive"),
    ("keys", "host.cli.keys",
     "create the project CA and the host's and thimbles' certificates for mutual TLS"),
]


def _chosen(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is one), None if none."""
    names = {name for name, _, _ in SUBCOMMANDS}
    return next((a for a in argv if a in names), None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the subcommand ``argv`` names is imported and registered in full
    (each command module imports what it needs at module level, so ``--help`` and every other
    command stay quick); the others are listed with their one-line help. ``argv`` None
    registers every subcommand (for tools that walk the whole parser)."""
    parser = argparse.ArgumentParser(
        prog="thimble-host",
        description="Teleoperate a team of robot manipulators with wearable fingertip haptics "
        "(Music et al.): thimble links, operator input, subtask control, MuJoCo team.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-vv for debug); also after the subcommand")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = None if argv is None else _chosen(argv)
    for name, module, help_text in SUBCOMMANDS:
        if argv is None or name == chosen:
            importlib.import_module(module).register(sub)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    add_verbose_everywhere(parser)
    parser.epilog = ("Exit codes: 0 the command did what it said, 1 a failure at run time, "
                     "2 a usage or configuration error. Docs: docs/cli.md.")
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    def v(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    return f"thimble-host {v('thimble-host')} (pi-thimble {v('pi-thimble')})"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    # one exit-code rule for every subcommand (docs/cli.md): no traceback without -vv
    return run_command(f"thimble-host {args.command}", lambda: args.func(args),
                       verbose=args.verbose,
                       usage_errors=(GainError, OperatorConfigError),
                       failures=(RecordingError, ControllerError, OperatorError, RuntimeError))


if __name__ == "__main__":
    sys.exit(main())
