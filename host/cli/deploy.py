"""`thimble-host deploy [user@]host`: install or update pi-thimble over SSH, check it is alive.

The steps and the target layout are described in :mod:`host.ops.deploy` and
docs/deploy.md. Exit codes: 0 deployed and alive, 1 a step failed, 2 invalid arguments or an
invalid device config (refused before any SSH).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path, PurePosixPath
from typing import Any

from pi_thimble import config as pconfig
from pi_thimble import rig as prig
from pi_thimble.config import ZenohLinkConfig
from pi_thimble.errors import ConfigError
from pi_thimble.security import is_loopback
from pi_thimble.zenoh_config import add_zenoh_arguments

from host.ops.deploy import INIT_SYSTEMS, DeployError, DeployOptions, Layout, SshTarget, deploy


def register(sub: Any) -> argparse.ArgumentParser:
    """Add the ``deploy`` subcommand to the dispatcher's subparsers."""
    p = sub.add_parser(
        "deploy",
        help="install or update pi-thimble on a Raspberry Pi over SSH and check it comes alive",
        description="Validate the device config (refused before any SSH if invalid), build the "
        "pi-thimble wheel, copy it with the Pi lock file, the config and the systemd unit over "
        "scp, create or update the venv on the target (a wheel is reinstalled only when its "
        "content changed; dependencies pinned by the lock), install and restart the unit "
        "(--init systemd) or restart a detached process with a pidfile (--init none), then "
        "wait until the device is alive on Zenoh (liveliness token, Info, State; the zenoh "
        "flags below configure that check's session: without --connect it connects to the "
        "config's listen endpoints, 0.0.0.0 replaced by HOST, and its connect endpoints; "
        "--tls-dir for a device with mutual TLS). Every step is printed. Re-running is safe. "
        "OpenSSH client in BatchMode: key authentication only.",
        epilog="Layout: /opt/pi-thimble/{venv,wheels}, /etc/pi-thimble/{thimble.toml,tls/}, "
        "/var/lib/pi-thimble (all under --target-dir DIR when given). Exit codes: 0 deployed "
        "and alive, 1 a step failed, 2 invalid arguments or config. Docs: docs/deploy.md.",
    )
    p.add_argument("target", metavar="[USER@]HOST", help="the SSH destination, e.g. pi@thimble1")
    ssh = p.add_argument_group("ssh")
    ssh.add_argument("--port", "-p", type=int, default=None, help="SSH port (default 22)")
    ssh.add_argument("--identity", "-i", default=None, metavar="KEY",
                     help="private key file (with IdentitiesOnly=yes)")
    ssh.add_argument("--ssh-config", default=None, metavar="FILE",
                     help="ssh -F FILE (/dev/null: ignore ~/.ssh/config)")
    ssh.add_argument("--known-hosts", default=None, metavar="FILE",
                     help="UserKnownHostsFile (default ssh's; new host keys are accepted on "
                     "first use, StrictHostKeyChecking=accept-new, unless --ssh-option says)")
    ssh.add_argument("--ssh-option", "-o", action="append", default=[], metavar="OPT",
                     help="extra ssh/scp -o option, e.g. StrictHostKeyChecking=yes (repeatable)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="device config TOML to install as thimble.toml (default: the shipped "
                   "pi_thimble/default.toml)")
    p.add_argument("--target-dir", default="/", metavar="DIR",
                   help="root of the layout on the target (default /: /opt, /etc, /var/lib)")
    p.add_argument("--credentials", default=None, metavar="DIR",
                   help="the device's TLS files ca.pem, cert.pem, key.pem (from `thimble-host "
                   "keys issue <device>`: <keys>/devices/<device>/), installed in "
                   "<etc>/tls/ (key mode 0600)")
    p.add_argument("--extra-wheel", action="append", default=[], metavar="WHL",
                   help="another wheel for the target venv, installed with --no-deps "
                   "(repeatable; e.g. a driver library built for the target)")
    p.add_argument("--wheel", default=None, metavar="WHL",
                   help="use this pi-thimble wheel instead of building one from firmware/")
    p.add_argument("--lock", default=None, metavar="FILE",
                   help="pip constraints for the target (default firmware/requirements-pi.lock)")
    p.add_argument("--extras", default=None, metavar="LIST",
                   help="pi-thimble extras, comma separated (default: what the config needs: "
                   "spi/i2c/serial/gpio for backend pi, serial/can for such links; '' none)")
    p.add_argument("--python", default="python3", metavar="CMD",
                   help="the target's Python for the venv (default python3)")
    p.add_argument("--init", choices=INIT_SYSTEMS, default="systemd",
                   help="systemd: install the unit and restart it (default, a real Pi); none: "
                   "stop the pidfile's process and start `pi-thimble run` detached "
                   "(containers, tests)")
    p.add_argument("--alive-timeout", type=float, default=30.0, metavar="S",
                   help="how long to wait for the device on Zenoh [s] (default 30)")
    p.add_argument("--calibration", action="append", default=[], metavar="ID=FILE",
                   help="install FILE (from `pi-thimble calibrate`) as thimble ID's calibration "
                   "(its calibration_path) when the target has none; repeat per thimble")
    p.add_argument("--dry-run", action="store_true",
                   help="validate the config and print the commands and the install script; "
                   "touch nothing")
    # the alive check's Zenoh session: without --connect it connects to the config's listen
    # endpoints (0.0.0.0 replaced by HOST) and connect endpoints; --tls-dir for mutual TLS
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Deploy; print each step and a summary. Exit 0 ok, 1 a step failed, 2 bad input."""
    def bad(msg: str) -> int:
        print(f"thimble-host deploy: {msg}", file=sys.stderr)
        return 2

    if args.port is not None and not 0 < args.port < 65536:
        return bad(f"--port {args.port} is not allowed; allowed: 1..65535")
    if not args.alive_timeout > 0:
        return bad(f"--alive-timeout {args.alive_timeout} is not allowed; allowed: > 0")
    root = PurePosixPath(args.target_dir)
    if not root.is_absolute():
        return bad(f"--target-dir {args.target_dir!r} is not allowed; allowed: an absolute "
                   "path on the target")
    config_path = Path(args.config) if args.config else Path(
        pconfig.__file__).with_name("default.toml")
    try:
        # refused here, before anything else (deploy() validates it again as its step 1);
        # a [[thimbles]] config (one-Pi rig) too
        cfg = prig.load(config_path).thimbles[0]  # what they share: backend, links
    except ConfigError as exc:
        return bad(f"config {config_path} refused, nothing was copied: {exc}")
    except OSError as exc:
        return bad(f"config {config_path}: cannot read it ({exc})")
    try:
        target = SshTarget.parse(args.target, port=args.port, identity=args.identity,
                                 ssh_config=args.ssh_config, known_hosts=args.known_hosts,
                                 options=tuple(args.ssh_option))
    except DeployError as exc:
        return bad(str(exc))
    # --- one-Pi rig: --calibration ID=FILE, each thimble its own file ---
    cals: list[tuple[int, Path]] = []
    for spec in args.calibration:
        dev, sep, path = spec.partition("=")
        if not sep or not dev.strip().isdigit() or not path:
            return bad(f"--calibration = {spec!r} is not allowed; allowed: ID=FILE, e.g. "
                       "1=calibration-1.json")
        cals.append((int(dev), Path(path)))
    # --- end one-Pi rig ---
    for line in _config_warnings(cfg, config_path, target.host, given=args.config is not None):
        print(f"thimble-host deploy: WARNING: {line}", file=sys.stderr, flush=True)
    extras = None if args.extras is None else tuple(
        x.strip() for x in args.extras.split(",") if x.strip())
    opts = DeployOptions(
        target=target, config=config_path, layout=Layout(root), init=args.init,
        credentials=Path(args.credentials) if args.credentials else None,
        extra_wheels=tuple(Path(w) for w in args.extra_wheel),
        wheel=Path(args.wheel) if args.wheel else None,
        lock=Path(args.lock) if args.lock else None, extras=extras, python=args.python,
        zenoh_args=args, alive_timeout=args.alive_timeout, dry_run=args.dry_run,
        calibrations=tuple(cals))
    try:
        deploy(opts, say=lambda line: print(line, flush=True))
    except DeployError as exc:
        print(f"thimble-host deploy: FAILED: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


def _config_warnings(cfg: Any, path: Path, host: str, *, given: bool) -> list[str]:
    """What in the device config will not work on a real Pi at ``host`` (said, not refused:
    a test target on this machine may want exactly that)."""
    local = host in ("localhost", "127.0.0.1", "::1")
    out = []
    src = f"the {'given' if given else 'shipped default'} config {path}"
    if cfg.hardware.backend == "emulated" and not local:
        out.append(f"{src} has hardware.backend = 'emulated': the thimble on {host} will be "
                   "the emulator, not its FSR and servos (pass --config with backend 'pi', "
                   "e.g. firmware/examples/pi.toml)")
    for lc in cfg.links:
        if isinstance(lc, ZenohLinkConfig) and lc.listen and not local \
                and all(is_loopback(e) for e in lc.listen):
            out.append(f"{src} listens only on {', '.join(lc.listen)}: the host cannot reach "
                       f"the device on {host} (listen on tls/0.0.0.0:7447 with --credentials, "
                       "as firmware/examples/pi.toml does)")
    return out
