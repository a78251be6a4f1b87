"""Deploy pi-thimble to a Raspberry Pi (or any Linux target) over SSH; check it comes alive.

The steps, each printed as it happens (``thimble-host deploy``, docs/deploy.md):

1. **config**: the device config is validated here with :mod:`pi_thimble.config` before
   anything else; an invalid one is refused with the field-naming error, before any SSH.
2. **wheel**: the ``pi-thimble`` wheel is built from ``firmware/`` (a copy in a temporary
   directory, offline: ``pip wheel --no-deps --no-build-isolation --no-index``). Its content
   digest (names and contents of its members, not the zip's timestamps) says whether the
   target's copy is the same.
3. **target**: one SSH call probes the target (user, kernel, machine, Python, systemd) and
   makes a private staging directory.
4. **copy**: ``scp`` copies the wheel(s), the Pi lock file, the config, the unit, the TLS files
   and the install script into the staging directory.
5. **install**: the install script (POSIX sh, run over SSH) lays out the target, creates or
   keeps the venv (kept when its Python is the target's ``python3``), force-reinstalls a wheel
   only when its digest changed, installs the dependencies constrained by the lock (pip leaves
   satisfied ones alone), installs config and TLS files, then starts the service: with
   ``--init systemd`` it installs the unit, ``daemon-reload``, ``enable``, ``restart`` (which
   waits for the service's READY=1); with ``--init none`` it stops the previous process named
   by the pidfile, runs ``pi-thimble check``, starts ``pi-thimble run`` detached (setsid) with
   a pidfile and a log file. Every step that needs root uses ``sudo -n`` when the SSH user is
   not root (systemd only). Re-running is safe: what is unchanged is kept, the service restarts.
6. **alive**: a Zenoh session on this host connects to the device's endpoints
   (multicast scouting off) and :class:`host.bridge.discovery.ThimbleDirectory` waits for the
   device's liveliness token, its Info (firmware and protocol versions) and a State.

Target layout (``--target-dir DIR`` roots all of it under DIR)::

    /opt/pi-thimble/venv                  the virtual environment (bin/pi-thimble)
    /opt/pi-thimble/wheels                the wheels installed, and requirements-pi.lock
    /opt/pi-thimble/share/doc             deploy.md, device.md (the unit's Documentation=)
    /etc/pi-thimble/thimble.toml          the device config
    /etc/pi-thimble/tls/                  ca.pem, cert.pem, key.pem (key mode 0600)
    /var/lib/pi-thimble                   state: calibration; pidfile and log with --init none
    /etc/systemd/system/pi-thimble.service   (--init systemd; not moved by --target-dir)
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.resources
import logging
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import pi_thimble
from pi_thimble import rig as prig
from pi_thimble.config import CanLinkConfig, Config, SerialLinkConfig, ZenohLinkConfig
from pi_thimble.errors import ConfigError
from pi_thimble.fsr import load_calibration
from pi_thimble.rig import Rig
from pi_thimble.zenoh_config import make_config
from pi_thimble.zenoh_session import open_session

from host.bridge.discovery import ThimbleDirectory
from host.bridge.zenoh_args import zenoh_config
from host.controller.errors import ControllerError

log = logging.getLogger(__name__)

SERVICE_NAME = "pi-thimble"
SERVICE_USER = "pi-thimble"
#: device-node groups of Raspberry Pi OS (spidev, i2c-dev, gpiochip) and serial ports
SERVICE_GROUPS = ("gpio", "spi", "i2c", "dialout")
UNIT_PATH = "/etc/systemd/system/pi-thimble.service"
INIT_SYSTEMS = ("systemd", "none")
TLS_FILES = ("ca.pem", "cert.pem", "key.pem")
#: the unit's default paths, replaced by the layout's
DEFAULT_OPT, DEFAULT_ETC, DEFAULT_STATE = "/opt/pi-thimble", "/etc/pi-thimble", \
    "/var/lib/pi-thimble"
_BUILD_IGNORE = shutil.ignore_patterns("build", "dist", "*.egg-info", "__pycache__", "*.pyc",
                                       ".pytest_cache", ".ruff_cache")

Printer = Callable[[str], None]


class DeployError(ControllerError, RuntimeError):
    """A deploy step failed; the message says which step and why."""


# ----------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Layout:
    """Where things go on the target; ``root`` "/" is the default layout."""

    root: PurePosixPath = PurePosixPath("/")

    def _under(self, path: str) -> PurePosixPath:
        return self.root / path.lstrip("/")

    @property
    def opt(self) -> PurePosixPath:
        return self._under(DEFAULT_OPT)

    @property
    def venv(self) -> PurePosixPath:
        return self.opt / "venv"

    @property
    def wheels(self) -> PurePosixPath:
        return self.opt / "wheels"

    @property
    def doc(self) -> PurePosixPath:
        return self.opt / "share" / "doc"

    @property
    def etc(self) -> PurePosixPath:
        return self._under(DEFAULT_ETC)

    @property
    def config(self) -> PurePosixPath:
        return self.etc / "thimble.toml"

    @property
    def tls(self) -> PurePosixPath:
        return self.etc / "tls"

    @property
    def state(self) -> PurePosixPath:
        return self._under(DEFAULT_STATE)

    @property
    def pidfile(self) -> PurePosixPath:
        return self.state / "pi-thimble.pid"

    @property
    def logfile(self) -> PurePosixPath:
        return self.state / "pi-thimble.log"

    @property
    def executable(self) -> PurePosixPath:
        return self.venv / "bin" / "pi-thimble"


def render_unit(text: str, layout: Layout) -> str:
    """The shipped unit with the layout's paths in place of /opt, /etc and /var/lib ones.

    Outside the default layout the state directory is not systemd's StateDirectory
    (/var/lib/pi-thimble), so it is added as a ReadWritePaths= line.
    """
    out = (text.replace(DEFAULT_OPT, str(layout.opt)).replace(DEFAULT_ETC, str(layout.etc))
           .replace(DEFAULT_STATE, str(layout.state)))
    if layout.state != PurePosixPath(DEFAULT_STATE):
        out = out.replace("\nStateDirectory=pi-thimble\n",
                          f"\nStateDirectory=pi-thimble\nReadWritePaths={layout.state}\n")
    return out


def shipped_unit() -> str:
    """The unit file shipped in the pi_thimble package (pi_thimble/systemd/)."""
    return (importlib.resources.files("pi_thimble") / "systemd" / "pi-thimble.service") \
        .read_text("utf-8")


# ----------------------------------------------------------------------------- wheels


def firmware_source() -> Path:
    """The ``firmware/`` folder of this checkout (where pi_thimble is installed editable)."""
    src = Path(pi_thimble.__file__).resolve().parent.parent
    if not (src / "pyproject.toml").is_file():
        raise DeployError(f"wheel: no firmware/pyproject.toml next to {src / 'pi_thimble'} "
                          "(not a source checkout): pass --wheel with a built pi-thimble wheel")
    return src


def repo_root() -> Path:
    """The repository root (the folder holding ``firmware/`` and the host package)."""
    return firmware_source().parent


def build_wheel(source: Path, out_dir: Path, *, parts: Sequence[str] | None = None,
                python: str = sys.executable, timeout: float = 300.0) -> Path:
    """Build the wheel of the project at ``source`` into ``out_dir``; return its path.

    The project (or only ``parts`` of it) is copied to a temporary directory first, so the
    build leaves nothing in the source tree and two builds never share a build folder. Offline:
    ``--no-deps --no-build-isolation --no-index`` with the running environment's setuptools.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="thimble-wheel-") as tmp:
        src = Path(tmp) / "src"
        if parts is None:
            shutil.copytree(source, src, ignore=_BUILD_IGNORE)
        else:
            src.mkdir()
            for p in parts:
                s = source / p
                if s.is_dir():
                    shutil.copytree(s, src / p, ignore=_BUILD_IGNORE)
                else:
                    shutil.copy2(s, src / p)
        built = Path(tmp) / "out"
        cmd = [python, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
               "--no-index", "--disable-pip-version-check", str(src), "-w", str(built)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        wheels = sorted(built.glob("*.whl")) if built.is_dir() else []
        if r.returncode != 0 or len(wheels) != 1:
            raise DeployError(f"wheel: building {source} failed ({shlex.join(cmd)}):\n"
                              f"{r.stdout}{r.stderr}".rstrip())
        dest = out_dir / wheels[0].name
        shutil.copy2(wheels[0], dest)
    return dest


def wheel_digest(path: Path) -> str:
    """SHA-256 over the wheel's member names and contents (not the zip's timestamps): two
    builds of the same sources have the same digest."""
    h = hashlib.sha256()
    with zipfile.ZipFile(path) as z:
        for name in sorted(z.namelist()):
            h.update(name.encode("utf-8") + b"\0")
            h.update(hashlib.sha256(z.read(name)).digest())
    return h.hexdigest()


def wheel_metadata(path: Path) -> dict[str, list[str]]:
    """The wheel's METADATA headers, each a list of values (``Requires-Dist``, ``Name``...)."""
    from email.parser import Parser

    with zipfile.ZipFile(path) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        msg = Parser().parsestr(z.read(name).decode("utf-8"))
    out: dict[str, list[str]] = {}
    for k, v in msg.items():
        out.setdefault(k, []).append(v)
    return out


def extras_for(cfg: Config) -> tuple[str, ...]:
    """The pi-thimble extras a config needs: the drivers' bus libraries for ``backend = "pi"``
    and the libraries of serial / CAN links (the emulator needs none)."""
    ex: set[str] = set()
    hw = cfg.hardware
    if hw.backend == "pi":
        ex.add("spi" if hw.adc.chip == "mcp3008" else "i2c")
        ex.add({"pca9685": "i2c", "maestro": "serial", "lgpio": "gpio"}[hw.servos.driver])
    for lc in cfg.links:
        if isinstance(lc, SerialLinkConfig):
            ex.add("serial")
        elif isinstance(lc, CanLinkConfig):
            ex.add("can")
    return tuple(sorted(ex))


# ----------------------------------------------------------------------------- ssh


@dataclass(frozen=True)
class SshTarget:
    """``[user@]host`` with the OpenSSH client options used for every call.

    ``ssh_config``: a file for ``ssh -F`` (``/dev/null``: none; None: ssh's default lookup);
    ``known_hosts``: a UserKnownHostsFile (None: ssh's default); ``options``: extra ``-o``
    options (``StrictHostKeyChecking=yes``...). BatchMode is always on: no password prompt
    ever, a missing key fails at once.
    """

    host: str
    user: str | None = None
    port: int | None = None
    identity: str | None = None
    ssh_config: str | None = None
    known_hosts: str | None = None
    options: tuple[str, ...] = ()
    connect_timeout: float = 10.0

    @classmethod
    def parse(cls, spec: str, **kw: Any) -> SshTarget:
        """``user@host`` or ``host`` (``[v6addr]`` allowed); DeployError if malformed."""
        user, _, host = spec.rpartition("@")
        host = host.strip("[]")
        if not host or any(c.isspace() for c in spec) or spec.startswith("-"):
            raise DeployError(f"target = {spec!r} is not allowed; allowed: [user@]host")
        return cls(host=host, user=user or None, **kw)

    def describe(self) -> str:
        port = f":{self.port}" if self.port else ""
        return f"{self.user + '@' if self.user else ''}{self.host}{port}"

    def _options(self) -> list[str]:
        o: list[str] = []
        if self.ssh_config is not None:
            o += ["-F", self.ssh_config]
        o += ["-o", "BatchMode=yes", "-o", f"ConnectTimeout={max(1, round(self.connect_timeout))}"]
        if not any(x.split("=", 1)[0].lower() == "stricthostkeychecking" for x in self.options):
            o += ["-o", "StrictHostKeyChecking=accept-new"]
        if self.known_hosts is not None:
            o += ["-o", f"UserKnownHostsFile={self.known_hosts}"]
        if self.identity is not None:
            o += ["-i", self.identity, "-o", "IdentitiesOnly=yes"]
        for x in self.options:
            o += ["-o", x]
        return o

    def destination(self) -> str:
        return f"{self.user}@{self.host}" if self.user else self.host

    def ssh_argv(self, command: str) -> list[str]:
        """``ssh ... dest -- command`` (command: one shell string run by the remote shell)."""
        port = ["-p", str(self.port)] if self.port else []
        return ["ssh", *self._options(), *port, self.destination(), "--", command]

    def scp_argv(self, sources: Sequence[Path], remote_dir: str) -> list[str]:
        """``scp`` the local files into ``remote_dir`` on the target."""
        port = ["-P", str(self.port)] if self.port else []
        host = f"[{self.host}]" if ":" in self.host else self.host
        dest = f"{self.user}@{host}" if self.user else host
        return ["scp", "-q", *self._options(), *port, *map(str, sources), f"{dest}:{remote_dir}/"]


def _run(argv: list[str], *, timeout: float, step: str, input_text: str | None = None,
         echo: Printer | None = None) -> str:
    """Run a local command (ssh/scp); its stdout (lines echoed as they come with ``echo``)."""
    log.debug("run: %s", shlex.join(argv))
    if echo is None:
        try:
            r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout,
                               input=input_text, stdin=None if input_text else subprocess.DEVNULL)
        except subprocess.TimeoutExpired as exc:
            raise DeployError(f"{step}: timed out after {timeout:g} s: {shlex.join(argv)}") \
                from exc
        if r.returncode != 0:
            raise DeployError(f"{step}: failed (exit {r.returncode}): "
                              f"{(r.stderr or r.stdout).strip()}")
        return r.stdout
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines: list[str] = []

    def pump() -> None:  # echo the lines as they come; the wait below keeps the deadline
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            echo(line.rstrip("\n"))

    reader = threading.Thread(target=pump, name="deploy-output", daemon=True)
    reader.start()
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired as exc:
        raise DeployError(f"{step}: timed out after {timeout:g} s") from exc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        reader.join(5.0)
    if rc != 0:
        tail = "".join(lines[-5:]).strip()
        raise DeployError(f"{step}: failed on the target (exit {rc})" +
                          (f": {tail.splitlines()[-1]}" if tail else ""))
    return "".join(lines)


# ----------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class DeployOptions:
    """What ``thimble-host deploy`` was asked to do (see its --help)."""

    target: SshTarget
    config: Path
    layout: Layout = Layout()
    init: str = "systemd"
    credentials: Path | None = None
    extra_wheels: tuple[Path, ...] = ()
    wheel: Path | None = None  #: a pi-thimble wheel to use instead of building one
    lock: Path | None = None  #: default: firmware/requirements-pi.lock
    extras: tuple[str, ...] | None = None  #: default: from the config (extras_for)
    python: str = "python3"  #: the target's interpreter for the venv
    #: Zenoh flags for the alive check's session (``add_zenoh_arguments``: --connect,
    #: --tls-dir...); None: connect to the endpoints derived from the config
    zenoh_args: argparse.Namespace | None = None
    alive_timeout: float = 30.0
    install_timeout: float = 900.0
    dry_run: bool = False
    #: one-Pi rig: (device id, local calibration file) installed at that thimble's
    #: calibration_path on the target when none is there (an existing one is kept)
    calibrations: tuple[tuple[int, Path], ...] = ()


@dataclass
class DeployResult:
    """What a deploy did (also printed as its summary)."""

    target: str
    device_id: int
    wheel: str
    digest: str
    remote: dict[str, str] = field(default_factory=dict)  #: RESULT key=value from the target
    alive: dict[str, Any] | None = None
    seconds: float = 0.0
    device_ids: tuple[int, ...] = ()  #: every thimble of the config (one-Pi rig)
    alive_all: list[dict[str, Any]] = field(default_factory=list)  #: one per thimble


def check_endpoints(cfg: Config, host: str) -> tuple[str, ...]:
    """Where this host reaches the device: its Zenoh listen endpoints (an unspecified address
    0.0.0.0 / [::] replaced by the SSH host) and, for a device that connects out to a router
    or host, those endpoints too."""
    out: list[str] = []
    for lc in cfg.links:
        if not isinstance(lc, ZenohLinkConfig):
            continue
        for ep in lc.listen:
            proto, _, addr = ep.partition("/")
            hostpart, _, port = addr.rpartition(":")
            if hostpart in ("0.0.0.0", "[::]", "::"):
                h = f"[{host}]" if ":" in host else host
                ep = f"{proto}/{h}:{port}"
            out.append(ep)
        out.extend(lc.connect)
        break  # the first Zenoh link (the one --connect/--listen would override)
    return tuple(dict.fromkeys(out))


def _zenoh_prefix(cfg: Config) -> str | None:
    return next((lc.prefix for lc in cfg.links if isinstance(lc, ZenohLinkConfig)), None)


def install_script(opts: DeployOptions, stage: str, wheel: str, digest: str,
                   extra: Sequence[tuple[str, str]], tls: bool, docs: Sequence[str],
                   calibrations: Sequence[tuple[str, str]] = ()) -> str:
    """The POSIX sh script run on the target (from the staging directory ``stage``).
    ``calibrations``: (staged file name, target path) pairs, installed where none exists."""
    L = opts.layout
    q = shlex.quote
    # one-Pi rig: each thimble's calibration file, never replacing one already there
    cal_sh = "\n".join(
        f'if [ -e {q(dest)} ]; then\n'
        f'  if cmp -s "$STAGE/{q(name)}" {q(dest)}; then say "calibration {dest}: unchanged"; '
        f'else say "calibration {dest}: kept (the target has another one: calibrations are '
        f'never replaced by deploy)"; fi\n'
        f'else\n'
        f'  run mkdir -p {q(str(PurePosixPath(dest).parent))}\n'
        f'  run install -m 0644 "$STAGE/{q(name)}" {q(dest)}\n'
        f'  if [ "$INIT" = systemd ]; then run chown "$SERVICE_USER:$SERVICE_USER" {q(dest)}; fi\n'
        f'  say "calibration {dest}: installed"\n'
        f'fi' for name, dest in calibrations)
    extras = ",".join(opts.extras or ())
    spec = f"{L.wheels}/{wheel}" + (f"[{extras}]" if extras else "")
    v = {
        "STAGE": stage, "OPT": str(L.opt), "VENV": str(L.venv), "WHEELS": str(L.wheels),
        "DOC": str(L.doc), "ETC": str(L.etc), "CONFIG": str(L.config), "TLS": str(L.tls),
        "STATE": str(L.state), "PIDFILE": str(L.pidfile), "LOGFILE": str(L.logfile),
        "EXE": str(L.executable), "PY": opts.python, "INIT": opts.init, "SPEC": spec,
        "SERVICE_USER": SERVICE_USER, "SERVICE_GROUPS": " ".join(SERVICE_GROUPS),
        "UNIT_PATH": UNIT_PATH, "UNIT": f"{SERVICE_NAME}.service",
    }
    head = "\n".join(f"{k}={q(val)}" for k, val in v.items())
    wheel_line = f"install_wheel {q(wheel)} {q(digest)}"
    extra_lines = "\n".join(f"install_wheel {q(n)} {q(d)}" for n, d in extra)
    docs_sh = "\n".join(f'run install -m 0644 "$STAGE/{q(d)}" "$DOC/{q(d)}"' for d in docs)
    return render_install_template(
        head=head, pi_thimble_wheel=wheel_line, extra_wheels=extra_lines, docs=docs_sh,
        tls="1" if tls else "0", calibrations=cal_sh)


def install_template() -> str:
    """The install script's template, ``host/ops/deploy_install.sh`` (shipped with the
    package): a POSIX sh file whose ``@NAME@`` markers :func:`render_install_template` fills."""
    path = importlib.resources.files("host.ops").joinpath("deploy_install.sh")
    return path.read_text("utf-8")


def render_install_template(**parts: str) -> str:
    """The template with each ``@NAME@`` (upper-cased keyword) replaced by its text; a marker
    left over or a part the template lacks is a bug, not a silent gap."""
    text = install_template()
    for name, value in parts.items():
        marker = f"@{name.upper()}@"
        if marker not in text:
            raise DeployError(f"install template has no {marker}")
        text = text.replace(marker, value)
    if re.search(r"@[A-Z_]+@", text):
        raise DeployError(f"install template: unfilled {re.findall(r'@[A-Z_]+@', text)}")
    return text


# ----------------------------------------------------------------------------- alive check


def check_alive(endpoints: Sequence[str], prefix: str, device_id: int, timeout: float,
                zenoh_args: argparse.Namespace | None = None) -> dict[str, Any] | None:
    """Connect to ``endpoints`` (scouting off; the Zenoh flags in ``zenoh_args`` on top, e.g.
    --connect or --tls-dir) and wait up to ``timeout`` [s] for the device's liveliness token,
    its Info and a State; a summary dict, or None if it did not come."""
    try:
        conf = (make_config(mode="peer", connect=list(endpoints)) if zenoh_args is None
                else zenoh_config(zenoh_args, connect=tuple(endpoints)))
    except ConfigError as exc:
        raise DeployError(f"alive: the check's Zenoh session: {exc}") from exc
    if zenoh_args is not None and zenoh_args.connect:
        endpoints = list(zenoh_args.connect)
    t0 = time.monotonic()
    with open_session(conf) as session, ThimbleDirectory(session, prefix) as directory:
        entry = directory.wait_device(device_id, timeout)
    if entry is None or entry.info is None or entry.state is None:
        return None
    i, s = entry.info, entry.state
    return {"device_id": device_id, "name": i.name, "firmware_version": i.firmware_version,
            "protocol_version": int(i.protocol_version), "mode": s.mode.name,
            "reason": s.reason.name, "force_n": s.force, "after_s": time.monotonic() - t0,
            "endpoints": list(endpoints)}


# ----------------------------------------------------------------------------- deploy


def _parse_results(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("RESULT "):
            k, _, val = line[7:].partition("=")
            out[k.strip()] = val.strip()
    return out


def _docs() -> list[Path]:
    try:
        docs = repo_root() / "docs"
    except DeployError:
        return []
    return [p for p in (docs / "deploy.md", docs / "device.md") if p.is_file()]


@dataclass
class _Plan:
    """What step 1 found: the validated config and everything the later steps need."""

    opts: DeployOptions
    rig: Rig
    cfg: Config
    by_id: dict[int, Config]
    cal_stage: list[tuple[Path, str, str]]  #: (local file, staged name, target path)
    creds: list[Path]
    lock: Path
    prefix: str | None
    endpoints: tuple[str, ...]


def _step_config(opts: DeployOptions, say: Printer, n: int) -> _Plan:
    """Step 1: the config (a single thimble or a [[thimbles]] rig), calibrations, credentials,
    extra wheels and the lock, checked before anything is copied."""
    try:
        # one-Pi rig: a [[thimbles]] config deploys every thimble in one service
        rig = prig.load(opts.config)
        cfg = rig.shared
    except ConfigError as exc:
        raise DeployError(f"config {opts.config}: {exc} (nothing was copied)") from exc
    except OSError as exc:
        raise DeployError(f"config {opts.config}: cannot read it ({exc})") from exc
    if opts.extras is None:
        opts = dataclasses.replace(opts, extras=extras_for(cfg))
    links = ", ".join(f"{lc.kind} " + (" ".join((*lc.listen, *lc.connect))
                                        if lc.kind == "zenoh" else
                                        getattr(lc, "url", getattr(lc, "channel", "")))
                      for lc in cfg.links)
    who = (f"device {cfg.device.id} ({cfg.device.name})" if not rig.multi else
           f"{len(rig.thimbles)} thimbles in one service: "
           + ", ".join(f"{c.device.id} ({c.device.name})" for c in rig.thimbles))
    say(f"[1/{n}] config {opts.config}: valid - {who}, "
        f"{cfg.rates.loop_hz:g} Hz, hardware {cfg.hardware.backend}, links: {links or 'none'}")
    # one-Pi rig: each thimble's own calibration file
    by_id = {c.device.id: c for c in rig.thimbles}
    cal_stage: list[tuple[Path, str, str]] = []  # (local, staged name, target path)
    for dev_id, local in opts.calibrations:
        if dev_id not in by_id:
            raise DeployError(f"--calibration {dev_id}={local}: no thimble {dev_id} in the "
                              f"config (ids: {', '.join(map(str, by_id))})")
        try:
            load_calibration(local)
        except ConfigError as exc:
            raise DeployError(f"--calibration {dev_id}={local}: {exc}") from exc
        cal_stage.append((local, f"calibration-{dev_id}{local.suffix or '.json'}",
                          str(by_id[dev_id].calibration_path)))
    for c in rig.thimbles:
        given = any(d == c.device.id for d, _ in opts.calibrations)
        say(f"       thimble {c.device.id} ({c.device.name}): calibration "
            f"{c.calibration_path}" + (" (from --calibration, if none is there)" if given
                                       else ""))
    creds: list[Path] = []
    if opts.credentials is not None:
        creds = [opts.credentials / f for f in TLS_FILES]
        missing = [str(p) for p in creds if not p.is_file()]
        if missing:
            raise DeployError(f"--credentials {opts.credentials}: missing {', '.join(missing)} "
                              f"(expected {', '.join(TLS_FILES)}, as written by "
                              "`thimble-host keys issue <device>`)")
    for lc in cfg.links:
        tls = getattr(lc, "tls", None)
        if tls is None:
            continue
        want = {str(opts.layout.tls / f) for f in TLS_FILES}
        have = {tls.ca, tls.cert, tls.key}
        if opts.credentials is None:
            say(f"       note: the config's TLS files ({', '.join(sorted(have))}) must already "
                "be on the target (--credentials DIR copies them)")
        elif have != want:
            say(f"       WARNING: --credentials installs {', '.join(sorted(want))} but the "
                f"config's [links.tls] names {', '.join(sorted(have))}")
    for w in opts.extra_wheels:
        if not (w.is_file() and w.suffix == ".whl"):
            raise DeployError(f"--extra-wheel {w}: not a wheel file")
    lock = opts.lock or firmware_source() / "requirements-pi.lock"
    if not lock.is_file():
        raise DeployError(f"lock {lock}: not found")
    prefix = _zenoh_prefix(cfg)
    endpoints = check_endpoints(cfg, opts.target.host)
    if opts.zenoh_args is not None and opts.zenoh_args.connect:
        endpoints = tuple(opts.zenoh_args.connect)
    return _Plan(opts=opts, rig=rig, cfg=cfg, by_id=by_id, cal_stage=cal_stage, creds=creds,
                 lock=lock, prefix=prefix, endpoints=tuple(endpoints))


def _step_alive(plan: _Plan, result: DeployResult, say: Printer, n: int) -> None:
    """Step 6: every thimble of the config alive on Zenoh, answering with the firmware that
    was installed."""
    opts, prefix, endpoints, by_id = plan.opts, plan.prefix, plan.endpoints, plan.by_id
    layout = opts.layout
    if prefix is None or not endpoints:
        say(f"[6/{n}] alive: not checked (no Zenoh link in the config)")
    for dev_id in (by_id if prefix is not None and endpoints else ()):
        assert prefix is not None
        alive = check_alive(endpoints, prefix, dev_id, opts.alive_timeout,
                            opts.zenoh_args)
        if alive is None:
            raise DeployError(
                f"alive: device {dev_id} not seen on Zenoh via {', '.join(endpoints)} "
                f"within {opts.alive_timeout:g} s (token, Info and a State expected); "
                + ("see `journalctl -u pi-thimble` on the target" if opts.init == "systemd"
                   else f"see {layout.logfile} on the target"))
        if result.alive is None:
            result.alive = alive
        result.alive_all.append(alive)
        deployed = result.remote.get("version")
        if deployed and alive["firmware_version"] != deployed:
            raise DeployError(f"alive: device {dev_id} answers with firmware "
                              f"{alive['firmware_version']} but {deployed} was installed: "
                              "another process with this device id is running")
        say(f"[6/{n}] alive: device {dev_id} ({alive['name']}) on Zenoh via "
            f"{', '.join(endpoints)} after {alive['after_s']:.1f} s: mode {alive['mode']} "
            f"({alive['reason']}), firmware {alive['firmware_version']}, protocol "
            f"{alive['protocol_version']}")


_PROBE = ('set -e; stage=$(mktemp -d "${{TMPDIR:-/tmp}}/pi-thimble-deploy.XXXXXX"); '
          'echo "stage=$stage"; echo "user=$(id -un)"; echo "uid=$(id -u)"; '
          'echo "system=$(uname -sr) $(uname -m)"; '
          'echo "python=$({python} -c '
          '\'import sys; print(sys.version.split()[0])\' 2>/dev/null || echo none)"; '
          'echo "systemd=$(if [ -d /run/systemd/system ]; then echo yes; else echo no; '
          'fi)"')


@dataclass
class _Staged:
    """What deploy copies to the target (in its temporary directory)."""

    wheel: Path
    digest: str
    extra: list[tuple[str, str]]  # extra wheels: (name, digest)
    files: list[Path]
    docs: list[Path]
    cal_pairs: list[tuple[str, str]]  # calibration files: (name, destination)

    def script(self, opts: DeployOptions, stage: str, creds: bool) -> str:
        return install_script(opts, stage, self.wheel.name, self.digest, self.extra, creds,
                              [d.name for d in self.docs], self.cal_pairs)


def deploy(opts: DeployOptions, say: Printer = print) -> DeployResult:
    """Run every step (module docstring), printing each; DeployError when one fails."""
    t0 = time.monotonic()
    if opts.init not in INIT_SYSTEMS:
        raise DeployError(f"--init = {opts.init!r} is not allowed; allowed: {INIT_SYSTEMS}")
    n = 6
    plan = _step_config(opts, say, n)  # 1. config, before anything else
    opts, cfg = plan.opts, plan.cfg
    with tempfile.TemporaryDirectory(prefix="thimble-deploy-") as tmpd:
        tmp = Path(tmpd)
        staged = _step_wheel_and_stage(opts, plan, tmp, say, n)  # 2. wheel, staged files
        result = DeployResult(target=opts.target.describe(), device_id=cfg.device.id,
                              wheel=staged.wheel.name, digest=staged.digest,
                              device_ids=tuple(plan.by_id))
        probe = _PROBE.format(python=shlex.quote(opts.python))
        if opts.dry_run:
            _dry_run(opts, plan, staged, probe, say, n)
            result.seconds = time.monotonic() - t0
            return result
        stage, facts = _step_target(opts, probe, say, n)  # 3. target
        try:
            _check_target(opts, facts)
            result.remote = _step_copy_and_install(opts, plan, staged, tmp, stage, say, n)
        finally:
            try:
                _run(opts.target.ssh_argv(f"rm -rf {shlex.quote(stage)}"), timeout=60.0,
                     step="clean-up")
            except DeployError as exc:
                log.warning("staging directory %s left on the target: %s", stage, exc)
    _step_alive(plan, result, say, n)  # 6. alive (every thimble of the config)
    result.seconds = time.monotonic() - t0
    r = result.remote
    say(f"deployed pi-thimble {r.get('version', '?')} to {result.target} in "
        f"{result.seconds:.1f} s: venv {r.get('venv', '?')}, wheels installed "
        f"{r.get('wheels_installed', '?')}, dependencies changed {r.get('deps_changed', '?')}, "
        f"config {r.get('config', '?')}, pid {r.get('pid', '?')}, "
        + ("alive" if result.alive else "alive not checked"))
    return result


def _step_wheel_and_stage(opts: DeployOptions, plan: _Plan, tmp: Path, say: Printer,
                          n: int) -> _Staged:
    """Step 2: the wheel (built, given, or named in a dry run) and the files staged beside it
    in ``tmp``: the unit, the config, the lock, credentials, docs, calibration files."""
    if opts.dry_run:
        wheel, digest = (opts.wheel or Path("pi_thimble-<version>-py3-none-any.whl")), "-"
        say(f"[2/{n}] wheel: would build {firmware_source()} (dry run)")
    else:
        wheel = opts.wheel if opts.wheel is not None else build_wheel(firmware_source(), tmp)
        digest = wheel_digest(wheel)
        say(f"[2/{n}] wheel: {'using' if opts.wheel else 'built'} {wheel.name} "
            f"({wheel.stat().st_size / 1e3:.0f} kB, digest {digest[:12]}), extras "
            f"[{','.join(opts.extras or ()) or 'none'}]")
    extra = [(w.name, "-" if opts.dry_run else wheel_digest(w)) for w in opts.extra_wheels]
    for (name, d), w in zip(extra, opts.extra_wheels, strict=True):
        say(f"       extra wheel {name} ({w.stat().st_size / 1e3:.0f} kB, digest {d[:12]}, "
            "installed with --no-deps)")
    unit = tmp / f"{SERVICE_NAME}.service"
    unit.write_text(render_unit(shipped_unit(), opts.layout), "utf-8")
    conf = tmp / "thimble.toml"
    shutil.copyfile(opts.config, conf)
    lock_copy = tmp / "requirements-pi.lock"
    shutil.copyfile(plan.lock, lock_copy)
    docs = _docs()
    cal_files = []
    for local, name, _dest in plan.cal_stage:
        shutil.copyfile(local, tmp / name)
        cal_files.append(tmp / name)
    cal_pairs = [(name, dest) for _, name, dest in plan.cal_stage]
    files = [wheel, *opts.extra_wheels, lock_copy, conf, unit, *plan.creds, *docs, *cal_files]
    return _Staged(wheel, digest, extra, files, docs, cal_pairs)


def _dry_run(opts: DeployOptions, plan: _Plan, staged: _Staged, probe: str, say: Printer,
             n: int) -> None:
    """Steps 3-6 as they would run: the commands, and the install script line by line."""
    stage = "<stage>"
    say(f"[3/{n}] target {opts.target.describe()}: would run "
        f"{shlex.join(opts.target.ssh_argv(f'sh -c {shlex.quote(probe)}'))}")
    say(f"[4/{n}] copy: would run {shlex.join(opts.target.scp_argv(staged.files, stage))}")
    script_text = staged.script(opts, stage, bool(plan.creds))
    say(f"[5/{n}] install: would run `sh {stage}/install.sh` on the target:")
    for line in script_text.splitlines():
        say(f"       | {line}")
    say(f"[6/{n}] alive: would wait {opts.alive_timeout:g} s for device "
        f"{plan.cfg.device.id} on Zenoh via {', '.join(plan.endpoints) or '(no Zenoh link)'}")


def _step_target(opts: DeployOptions, probe: str, say: Printer,
                 n: int) -> tuple[str, dict[str, str]]:
    """Step 3: what the target is (system, user, Python, systemd), and a staging directory
    made there; returns its path and the facts (``_check_target`` judges them)."""
    # sh -c: the probe is sh, whatever the remote user's login shell is
    out = _run(opts.target.ssh_argv(f"sh -c {shlex.quote(probe)}"),
               timeout=opts.target.connect_timeout + 30,
               step=f"target {opts.target.describe()}")
    facts = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
    stage = facts.get("stage", "")
    if not stage.startswith("/"):
        raise DeployError(f"target: no staging directory made ({out.strip()!r})")
    say(f"[3/{n}] target {opts.target.describe()}: {facts.get('system')}, user "
        f"{facts.get('user')} (uid {facts.get('uid')}), Python {facts.get('python')}, "
        f"systemd {facts.get('systemd')}; init {opts.init}; layout root {opts.layout.root}")
    return stage, facts


def _check_target(opts: DeployOptions, facts: dict[str, str]) -> None:
    """DeployError when the target cannot take the install: no Python, or no systemd for a
    systemd install."""
    if facts.get("python") == "none":
        raise DeployError(f"target: {opts.python} not found (install python3 and "
                          "python3-venv on the target)")
    if opts.init == "systemd" and facts.get("systemd") != "yes":
        raise DeployError("target: systemd is not running there; use --init none")


def _step_copy_and_install(opts: DeployOptions, plan: _Plan, staged: _Staged, tmp: Path,
                           stage: str, say: Printer, n: int) -> dict[str, str]:
    """Steps 4 and 5: copy the staged files and the install script, run it; returns the
    install's RESULT lines."""
    script = tmp / "install.sh"
    script.write_text(staged.script(opts, stage, bool(plan.creds)), "utf-8")
    files = [*staged.files, script]
    _run(opts.target.scp_argv(files, stage), timeout=300.0, step="copy")
    size = sum(p.stat().st_size for p in files)
    say(f"[4/{n}] copy: {len(files)} files ({size / 1e3:.0f} kB) to {stage}: "
        + ", ".join(p.name for p in files))
    say(f"[5/{n}] install on the target:")
    text = _run(opts.target.ssh_argv(f"sh {shlex.quote(stage)}/install.sh"),
                timeout=opts.install_timeout, step="install",
                echo=lambda line: None if line.startswith("RESULT ") else say(f"       {line}"))
    return _parse_results(text)
