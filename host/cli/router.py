"""`thimble-host router`: a Zenoh router for networks where host and thimbles need one.

    thimble-host router [--listen ENDPOINT ...] [--zenoh-config FILE] [--status-every S]

Prints its endpoints, then routes until SIGTERM/SIGINT and exits 0. Multicast scouting stays
off; without ``--listen`` it listens on tcp/127.0.0.1:7448 (loopback). Host and thimbles
connect to it with ``--connect ENDPOINT`` (``--mode client`` or peer).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from pi_thimble.cli.common import positive
from pi_thimble.errors import ConfigError
from pi_thimble.zenoh_config import add_zenoh_arguments
from pi_thimble.zenoh_session import settle_after_close

from host.bridge.router import DEFAULT_LISTEN, Router, RouterError, router_config


def register(sub: Any) -> argparse.ArgumentParser:
    """Add the ``router`` subcommand to the dispatcher's subparsers."""
    p = sub.add_parser(
        "router", help="run a Zenoh router",
        description="Run a Zenoh session in router mode that forwards between the host and the "
        "thimbles. Multicast scouting off; without --listen it listens on "
        f"{', '.join(DEFAULT_LISTEN)}. Runs until SIGTERM/SIGINT, then exits 0.")
    p.add_argument("--status-every", type=float, default=0.0, metavar="S",
                   help="print the number of connected sessions every S seconds (0: never)")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    positive("--status-every", args.status_every, allow_zero=True, unit="s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        conf, listen = router_config(args)
        router = Router(conf, listen)
    except RouterError as exc:
        if isinstance(exc.__cause__, ConfigError):  # a bad flag or config value: exit 2
            raise exc.__cause__ from None
        if "mode" in str(exc) and "allowed: router" in str(exc):
            raise ConfigError("--mode", args.mode, "router (or leave --mode out)") from None
        print(f"thimble-host router: {exc}", file=sys.stderr)
        return 1
    try:
        st = router.status()
        print(json.dumps({"router": st.zid, "listen": list(st.listen)}), flush=True)
        period = args.status_every if args.status_every > 0 else None
        while not stop.wait(period if period is not None else 3600.0):
            if period is not None:
                print(json.dumps({"sessions": router.status().sessions}), flush=True)
    finally:
        router.close()
        settle_after_close()
    print("router stopped", file=sys.stderr)
    return 0
