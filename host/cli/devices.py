"""`thimble-host devices`: list the thimbles seen on Zenoh (host.bridge.discovery)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from pi_thimble.zenoh_config import add_zenoh_arguments

from host.bridge.discovery import ThimbleDirectory
from host.bridge.zenoh_args import DEFAULT_PREFIX, DEVICE_ENDPOINTS, zenoh_config
from host.cli.common import positive, zenoh_session


def register(sub: Any) -> argparse.ArgumentParser:
    """Add the ``devices`` subcommand to the dispatcher's subparsers."""
    p = sub.add_parser(
        "devices", help="list the thimbles seen on Zenoh",
        description="Listen on Zenoh for S seconds and list every thimble seen: id, name, mode, "
        "firmware and protocol versions, link (zenoh or bridged serial/can), age of the last "
        "state and loss rate. Multicast scouting stays off; without --connect/--listen/"
        f"--zenoh-config it connects to {', '.join(DEVICE_ENDPOINTS)} (the device service's "
        "default).",
    )
    p.add_argument("--seconds", type=float, default=2.0, metavar="S",
                   help="how long to listen [s] (default 2)")
    p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    p.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"Zenoh key prefix (default {DEFAULT_PREFIX!r})")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def _fmt(v: Any, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict[str, Any]]) -> str:
    """A fixed-width table of :meth:`ThimbleEntry.to_dict` rows."""
    head = ("id", "name", "alive", "mode", "firmware", "proto", "link", "age [s]", "loss")
    lines = [head]
    for r in rows:
        link = r["link"] + (" (bridged)" if r["bridged"] else "")
        if r.get("clash"):  # duplicate ids
            link += f" CLASH: {r['services']} services"
        loss = f"{100 * r['loss_rate']:.1f} %" if r["received"] else "-"
        lines.append((
            str(r["id"]), _fmt(r["name"]), "yes" if r["alive"] else "no", _fmt(r["mode"]),
            _fmt(r["firmware_version"]), _fmt(r["protocol_version"]), link,
            _fmt(r["age_s"], ".3f"), loss,
        ))
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
                     for row in lines)


def run(args: argparse.Namespace) -> int:
    """Listen, then print what was seen. Exit 0 (also when nothing was seen)."""
    positive("--seconds", args.seconds, unit="s")
    with zenoh_session(zenoh_config(args, connect=DEVICE_ENDPOINTS)) as session:
        with ThimbleDirectory(session, args.prefix) as directory:
            time.sleep(args.seconds)
            # give pending info queries of live thimbles a last chance
            directory.wait_for(lambda es: all(e.info is not None for e in es if e.alive),
                               timeout=1.0)
            entries = directory.entries()
            rows = [e.to_dict() for e in entries]
    # --- duplicate ids: a clash is reported by name, never merged into one row ---
    clashes = [e.clash_text() for e in entries if e.clash]
    # --- end duplicate ids ---
    if args.json:
        print(json.dumps(rows, indent=2))
    elif rows:
        print(table(rows))
        for text in clashes:
            print(f"CLASH: {text}")
    else:
        print(f"no thimbles seen under {args.prefix}/thimble/* in {args.seconds:g} s",
              file=sys.stderr)
    return 0
