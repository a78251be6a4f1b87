"""Checks and helpers that several ``thimble-host`` subcommands share (docs/cli.md).

Every check here raises :class:`pi_thimble.errors.ConfigError` worded as a flag, which the
dispatcher turns into one line on stderr and exit 2, before the command has changed anything.
"""

from __future__ import annotations

import argparse
import contextlib
import re

import zenoh
from pi_thimble.cli.common import input_file, output_dir, output_file, positive
from pi_thimble.errors import ConfigError, RunError
from pi_thimble.zenoh_session import open_session

from host.session.live_view import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, LiveView
from host.team.interface import RobotTeam

__all__ = ["check_robots", "input_file", "open_zenoh", "output_dir", "output_file", "positive"]

ROBOTS_MIN, ROBOTS_MAX = 2, 8  # the MuJoCo team's range


def check_robots(n: int, flag: str = "--robots") -> int:
    """ConfigError unless ``ROBOTS_MIN <= n <= ROBOTS_MAX`` (the simulated team's range)."""
    if not ROBOTS_MIN <= n <= ROBOTS_MAX:
        raise ConfigError(flag, n, f"an integer {ROBOTS_MIN}..{ROBOTS_MAX} (arms of the team)")
    return n


def describe_endpoints(conf: zenoh.Config) -> str:
    """'mode peer, connect [...], listen [...]' of a zenoh.Config (for messages)."""
    def get(key: str) -> object:
        try:
            return conf.get_json(key)
        except Exception:  # noqa: BLE001 - only for a message
            return "?"

    return (f"mode {get('mode')}, connect {get('connect/endpoints')}, "
            f"listen {get('listen/endpoints')}")


def open_zenoh(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(conf)``; a failure becomes RunError (exit 1) naming the endpoints and
    what to do."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise RunError(
            f"cannot open the Zenoh session ({describe_endpoints(conf)}): {zenoh_message(exc)}. "
            "In client mode "
            "a router must listen at a --connect endpoint (`thimble-host router --listen "
            "ENDPOINT`); a --listen endpoint must be a free local port") from exc


def zenoh_session(conf: zenoh.Config) -> contextlib.AbstractContextManager[zenoh.Session]:
    """``with zenoh_session(conf) as session:`` — :func:`open_zenoh`'s errors, and
    :func:`pi_thimble.zenoh_session.open_session`'s close, join and settle on the way out."""
    return open_session(conf, opener=open_zenoh)


def zenoh_message(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source location it appends."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.*", "", str(exc)).strip().rstrip("!.") or repr(exc)


def zenoh_args_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, k, None) for k in ("connect", "listen", "zenoh_config"))


def tcp_port(text: str) -> int:
    """argparse type: a TCP port 1..65535 (argparse names the flag and exits 2)."""
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed; allowed: a TCP port "
                                         "1..65535")
    return v


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    """``--view`` and its ports (run, demo): the live view in Rerun's web viewer."""

    g = p.add_argument_group("live view (docs/session.md)")
    g.add_argument("--view", action="store_true",
                   help="show the session live: the team, the object, the thimbles' platforms "
                   "and force/pose plots in Rerun's web viewer on 127.0.0.1 (the address is "
                   "printed)")
    g.add_argument("--view-port", type=tcp_port, default=DEFAULT_WEB_PORT, metavar="PORT",
                   help=f"the web viewer's port (default {DEFAULT_WEB_PORT})")
    g.add_argument("--view-data-port", type=tcp_port, default=DEFAULT_GRPC_PORT,
                   metavar="PORT",
                   help=f"the viewer's data (gRPC) port (default {DEFAULT_GRPC_PORT})")


def open_view(args: argparse.Namespace, team: RobotTeam) -> LiveView | None:
    """A LiveView for ``--view`` (None without it); the address goes to stderr. A port in use
    or a missing rerun-sdk is a RunError naming it."""
    import sys

    if not getattr(args, "view", False):
        return None
    try:
        view = LiveView(team, web_port=args.view_port, grpc_port=args.view_data_port)
    except ImportError as exc:
        raise RunError(f"--view needs the rerun-sdk package ({exc}); install the project's "
                       "requirements.lock") from exc
    except Exception as exc:  # noqa: BLE001 - e.g. a port in use
        raise RunError(f"--view: the viewer could not start on ports {args.view_port} / "
                       f"{args.view_data_port} ({exc}); choose others with --view-port and "
                       "--view-data-port") from exc
    print(f"live view: open {view.url}", file=sys.stderr, flush=True)
    return view
