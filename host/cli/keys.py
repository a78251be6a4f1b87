"""`thimble-host keys`: the project CA and the certificates for mutual TLS (host.ops.pki).

    thimble-host keys init   [--dir D] [--days N] [--host-san NAME]... [--force]
    thimble-host keys issue  DEVICE [--dir D] [--days N] [--san NAME]... [--force]
    thimble-host keys issue  --host [NAME] | --router NAME  [--dir D] [--san ...]
    thimble-host keys list   [--dir D] [--json]

The keys directory defaults to $THIMBLE_KEYS_DIR or ~/.config/thimble-host/keys and must not
be inside a git work tree unless git ignores it. Nothing here prints key material: only
paths, names, validity and fingerprints of certificates. Exit codes: 0 ok, 2 refused (a bad
name or SAN, an existing file without --force, no CA yet, a keys directory inside a repository:
nothing written), 1 another failure at run time (docs/cli.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from host.ops.pki import (
    CA_DAYS,
    HOST_CN,
    LEAF_DAYS,
    KeyStore,
    PkiError,
    cert_summary,
    device_cn,
    host_cn,
    parse_san,
    read_cert,
    router_cn,
)

if TYPE_CHECKING:
    from host.ops.pki import Credentials, KeyStore


def register(sub: Any) -> argparse.ArgumentParser:
    """Add the ``keys`` subcommand to the dispatcher's subparsers."""
    p = sub.add_parser(
        "keys", help="create the project CA and the host's and thimbles' certificates",
        description="Create and list the credentials for mutual TLS between the host, the "
        "thimbles and a router (docs/security.md): one project CA (EC P-256), one certificate "
        "per identity with its CN (pt-host, pt-thimble-<device>, pt-router-<name>), "
        "serverAuth+clientAuth, SANs localhost, 127.0.0.1 and --san. Layout: <dir>/ca/, "
        "<dir>/host/, <dir>/devices/<device>/ (ca.pem, cert.pem, key.pem); keys 0600, "
        "folders 0700, never overwritten without --force.",
    )
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--dir", default=None, metavar="D",
                        help="keys directory (default $THIMBLE_KEYS_DIR or "
                        "~/.config/thimble-host/keys; never inside the repository)")

    sp = ks.add_parser("init", help="create the project CA and the host's certificate")
    common(sp)
    sp.add_argument("--days", type=float, default=None, metavar="N",
                    help="CA validity [days] (default 3650); the host's: 825")
    sp.add_argument("--host-san", action="append", default=[], metavar="NAME",
                    help="extra SAN of the host's certificate: its IP or DNS name (repeatable)")
    sp.add_argument("--force", action="store_true",
                    help="replace an existing CA (every certificate it signed stops being "
                    "trusted: re-issue and re-deploy them)")
    sp.set_defaults(func=cmd_init)

    sp = ks.add_parser("issue", help="issue a thimble's (or the host's, a router's) certificate")
    common(sp)
    sp.add_argument("device", nargs="?", default=None,
                    help="thimble name (CN pt-thimble-<device>; folder devices/<device>)")
    who = sp.add_mutually_exclusive_group()
    who.add_argument("--host", nargs="?", const="", default=None, metavar="NAME",
                     help="the host's certificate (CN pt-host; with NAME: pt-host-<NAME>)")
    who.add_argument("--router", default=None, metavar="NAME",
                     help="a router's certificate (CN pt-router-<NAME>)")
    sp.add_argument("--san", action="append", default=[], metavar="NAME",
                    help="extra SAN: the Pi's IP address or hostname that peers connect to "
                    "(repeatable; localhost and 127.0.0.1 are always included)")
    sp.add_argument("--days", type=float, default=None, metavar="N",
                    help="validity [days] (default 825)")
    sp.add_argument("--force", action="store_true", help="re-issue over an existing one")
    sp.set_defaults(func=cmd_issue)

    sp = ks.add_parser("list", help="list the CA and the certificates with their validity")
    common(sp)
    sp.add_argument("--json", action="store_true", help="print JSON")
    sp.set_defaults(func=cmd_list)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    return p


def _store(args: argparse.Namespace) -> KeyStore:
    return KeyStore(args.dir)


def _report(fn: Any, args: argparse.Namespace) -> int:
    try:
        return int(fn(args) or 0)
    except PkiError as exc:  # refused before anything was written: a usage error
        print(f"thimble-host keys {args.keys_command}: {exc}", file=sys.stderr)
        return 2


def _print_creds(kind: str, cn: str, creds: Credentials) -> None:
    s = cert_summary(read_cert(creds.cert))
    print(f"{kind:8s} {cn}: {creds.cert.parent}/ (ca.pem, cert.pem, key.pem 0600); "
          f"SANs {', '.join(s['sans'])}; valid until {s['not_after']}")


def cmd_init(args: argparse.Namespace) -> int:
    def do(a: argparse.Namespace) -> int:
        for san in a.host_san:  # refused before the CA is written
            try:
                parse_san(san)
            except PkiError as exc:
                raise PkiError(str(exc).replace("--san", "--host-san", 1)) from None
        store = _store(a)
        ca = store.init(days=a.days or CA_DAYS, force=a.force)
        print(f"CA       pt-ca: {ca} (key {store.ca_dir / 'ca.key'}, 0600)")
        creds = store.issue_host(None, sans=a.host_san, force=a.force)
        _print_creds("host", HOST_CN, creds)
        print(f"next: thimble-host keys issue <device> --san <Pi's IP or hostname> "
              f"--dir {store.root}")
        return 0

    return _report(do, args)


def cmd_issue(args: argparse.Namespace) -> int:
    def do(a: argparse.Namespace) -> int:
        store = _store(a)
        kw = {"sans": a.san, "days": a.days or LEAF_DAYS, "force": a.force}
        if a.host is not None:
            if a.device:
                raise PkiError("give either DEVICE or --host, not both")
            creds = store.issue_host(a.host or None, **kw)
            _print_creds("host", host_cn(a.host or None), creds)
        elif a.router is not None:
            if a.device:
                raise PkiError("give either DEVICE or --router, not both")
            creds = store.issue_router(a.router, **kw)
            _print_creds("router", router_cn(a.router), creds)
        else:
            if not a.device:
                raise PkiError("DEVICE (a thimble name) is required, or --host / --router")
            creds = store.issue_device(a.device, **kw)
            _print_creds("device", device_cn(a.device), creds)
            print(f"deploy: thimble-host deploy user@pi --credentials {creds.cert.parent} "
                  "(installed as /etc/pi-thimble/tls/)")
        return 0

    return _report(do, args)


def cmd_list(args: argparse.Namespace) -> int:
    def do(a: argparse.Namespace) -> int:
        store = _store(a)
        rows = store.entries()
        if a.json:
            print(json.dumps({"dir": str(store.root), "entries": rows}, indent=2))
            return 0
        if not rows:
            print(f"no credentials in {store.root} (run `thimble-host keys init`)")
            return 0
        print(f"keys directory {store.root}")
        print(f"{'kind':7s} {'name':12s} {'CN':24s} {'valid until':26s} {'now':5s} SANs")
        for r in rows:
            print(f"{r['kind']:7s} {str(r['name']) or '-':12s} {r['cn']:24s} "
                  f"{r['not_after']:26s} {'ok' if r['valid_now'] else 'NO':5s} "
                  f"{', '.join(r['sans'])}")
        return 0

    return _report(do, args)
