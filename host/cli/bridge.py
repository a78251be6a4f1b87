"""`thimble-host bridge URL`: make a serial or CAN thimble appear on Zenoh (host.bridge.bridge)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from typing import Any

from pi_thimble.cli.common import can_problem, serial_port_problem
from pi_thimble.errors import ConfigError, ThimbleError
from pi_thimble.zenoh_config import add_zenoh_arguments

from host.bridge.bridge import Bridge, link_kind
from host.bridge.zenoh_args import DEFAULT_PREFIX, DEVICE_ENDPOINTS, zenoh_config
from host.cli.common import zenoh_session

log = logging.getLogger(__name__)


def register(sub: Any) -> argparse.ArgumentParser:
    """Add the ``bridge`` subcommand to the dispatcher's subparsers."""
    p = sub.add_parser(
        "bridge", help="make a thimble on a serial port or CAN bus appear on Zenoh",
        description="Bridge one thimble on a serial port or CAN bus onto Zenoh, where it looks "
        "like a Zenoh-native thimble (state, cmd, info, liveliness). Runs until SIGINT/SIGTERM. "
        f"Without --connect/--listen/--zenoh-config it listens on {', '.join(DEVICE_ENDPOINTS)}, "
        "like the device service.",
    )
    p.add_argument("url", help="serial:///dev/ttyUSB0 | can://socketcan/can0 | "
                   "can://virtual/<channel>")
    p.add_argument("--device-id", type=int, default=1, metavar="N",
                   help="the thimble's device id, 0..65535 (default 1)")
    p.add_argument("--baud", type=int, default=None,
                   help="serial baud rate [bit/s] (default: the serial link's)")
    p.add_argument("--silence", type=float, default=0.5, metavar="S",
                   help="withdraw from Zenoh after S seconds without a state (default 0.5)")
    p.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"Zenoh key prefix (default {DEFAULT_PREFIX!r})")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Open the session and the bridge; serve until a signal; close both."""
    import zenoh

    if not 0 <= args.device_id <= 0xFFFF:
        raise ConfigError("--device-id", args.device_id, "an integer 0..65535")
    if not args.silence > 0:
        raise ConfigError("--silence", args.silence, "a number of seconds > 0")
    try:
        kind = link_kind(args.url)
    except ValueError as exc:
        raise ConfigError("URL", args.url, str(exc).split("allowed: ", 1)[-1]) from exc
    _check_url(args.url, kind)  # a port or interface that is not there: exit 2, before Zenoh
    link_kw: dict[str, Any] = {}
    if args.baud is not None:
        if kind != "serial":
            raise ConfigError("--baud", args.baud, "only with a serial URL")
        link_kw["baud"] = args.baud

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with zenoh_session(zenoh_config(args, listen=DEVICE_ENDPOINTS)) as session:
            with Bridge(args.url, session, args.prefix, args.device_id,
                        silence_timeout=args.silence, **link_kw) as bridge:
                print(f"bridging {kind} thimble {args.device_id} at {args.url} -> "
                      f"{args.prefix}/thimble/{args.device_id} (Ctrl-C to stop)",
                      file=sys.stderr)
                last_up = None
                warned: set[str] = set()  # duplicate ids / id mismatch, each reported once
                t_start = time.monotonic()
                while not stop.wait(0.5):
                    s = bridge.stats()
                    if s.up != last_up:
                        log.info("thimble %d %s", args.device_id, "up" if s.up else "not heard")
                        last_up = s.up
                    # --- duplicate ids and id mismatch ---
                    if bridge.clash is not None and "clash" not in warned:
                        warned.add("clash")
                        print(f"thimble-host bridge: CLASH: {bridge.clash}", file=sys.stderr)
                    elif bridge.clash is None:
                        warned.discard("clash")
                    wrong = bridge.wrong_id_frames()
                    if (wrong and s.states_forwarded == 0 and "id" not in warned
                            and time.monotonic() - t_start > 2.0):
                        warned.add("id")
                        print(f"thimble-host bridge: WARNING: forwarding nothing: {wrong} "
                              f"frames from {args.url} carry another device id than "
                              f"--device-id {args.device_id}", file=sys.stderr)
                    # --- end duplicate ids and id mismatch ---
                s = bridge.stats()
    except ConfigError:
        raise  # the session was closed and settled on the way out
    except (ThimbleError, zenoh.ZError) as exc:
        print(f"thimble-host bridge: {exc}", file=sys.stderr)
        return 1
    print(f"bridge stopped: {s.states_forwarded} states, {s.commands_forwarded} commands "
          f"forwarded, up {s.ups}x, down {s.downs}x", file=sys.stderr)
    return 0


def _check_url(url: str, kind: str) -> None:
    """ConfigError (exit 2) when the URL's serial port or CAN interface is not there."""
    if kind == "serial":
        problem = serial_port_problem(url)
    else:
        interface, _, channel = url[len("can://"):].partition("/")
        problem = can_problem(interface, channel)
    if problem:
        raise ConfigError("URL", url, f"a device URL this machine can open: {problem}")
