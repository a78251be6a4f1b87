"""Emulated thimble device services as separate processes (for the demo, experiment (iv), HIL).

Each thimble is the real device service, ``python -m pi_thimble.cli run --hardware emulated
--config <toml>``, in its own process: its own device id, its own Zenoh peer listening on
``tcp/127.0.0.1:<free port>``, multicast scouting off, a calibration path in a temporary folder
(so that nothing from the user's state is picked up). The host connects to every listed
endpoint (:func:`host_zenoh_config`). Processes are stopped with SIGTERM (the service ramps to
its safe pose and releases the hardware), then killed if they do not exit.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zenoh
from pi_thimble.config_toml import dumps
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.net import free_port
from pi_thimble.zenoh_config import add_zenoh_arguments, config_from, make_config

from host.bridge.client import ThimbleClient, VersionMismatchError
from host.errors import ControllerError

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "pt"


class ServiceError(ControllerError, RuntimeError):
    """A thimble service process could not be started or did not come up."""


#: travel of the emulated thimbles' platforms [m]: a 250 N/m finger needs gap + 7.5 mm for the
#: 1.9 N of a 12 N squeeze; the default geometry reaches 10 mm level within 1000–2000 µs
EMULATED_D_MAX_M = 0.010


@dataclass(frozen=True)
class ThimbleSpec:
    """One emulated thimble: finger name, device id (u16), Zenoh listen port, emulator seed,
    the finger's stiffness (None: drawn by the emulator from the seed), the platform's
    travel d_max [m] (None: the device's default limit) and where the emulator writes its
    ground truth (None: ``thimble-<id>.truth.csv`` in the services' work folder)."""

    name: str
    device_id: int
    port: int = 0  # 0: pick a free port on 127.0.0.1
    seed: int = 0
    finger_stiffness_n_m: float | None = None
    d_max_m: float | None = EMULATED_D_MAX_M
    truth_file: Path | None = None  # the emulator's truth file (docs/device.md)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"


def parse_thimbles(text: str) -> list[tuple[str, int]]:
    """``"thumb=1,index=2"`` → [("thumb", 1), ("index", 2)]; ``"none"`` or "" → [].

    Raises ValueError naming the entry and what is allowed.
    """
    text = text.strip()
    if text in ("", "none"):
        return []
    out: list[tuple[str, int]] = []
    for item in text.split(","):
        name, sep, ident = item.strip().partition("=")
        if not sep or not name or not ident.strip().isdigit() or not 0 <= int(ident) <= 0xFFFF:
            raise ValueError(f"--thimbles entry {item!r} is not allowed; allowed: "
                             "NAME=ID with ID an integer 0..65535, e.g. thumb=1,index=2")
        out.append((name.strip(), int(ident)))
    return out


def tls_endpoint(endpoint: str) -> str:
    """``tcp/127.0.0.1:P`` → ``tls/127.0.0.1:P``."""
    proto, _, addr = endpoint.partition("/")
    return f"tls/{addr}" if proto == "tcp" else endpoint


def service_toml(spec: ThimbleSpec, calibration_path: Path, prefix: str = DEFAULT_PREFIX,
                 tls_dir: Path | None = None) -> str:
    """The device config (TOML text) of one emulated thimble; unlisted fields take defaults.

    tls_dir: the thimble's credentials (ca.pem, cert.pem, key.pem, e.g.
    ``<keys>/devices/<name>``): then it listens on ``tls/`` with mutual TLS and its ACL
    (only pt-host may command it); without it, plain TCP on loopback.
    """
    ep = tls_endpoint(spec.endpoint) if tls_dir is not None else spec.endpoint
    link: dict[str, Any] = {"type": "zenoh", "mode": "peer", "connect": [], "listen": [ep],
                            "prefix": prefix, "multicast_scouting": False,
                            "security": "none" if tls_dir is None else "mtls"}
    if tls_dir is not None:
        link["tls"] = {k: (tls_dir / f).as_posix()
                       for k, f in (("ca", "ca.pem"), ("cert", "cert.pem"), ("key", "key.pem"))}
    conf: dict[str, Any] = {
        "calibration_path": calibration_path.as_posix(),
        "device": {"id": spec.device_id, "name": _name16(spec.name)},
        "rates": {"loop_hz": 100.0},
        "links": [link],
        "hardware": {"backend": "emulated", "emulator": _emulator_table(spec)},
    }
    if spec.d_max_m is not None:
        conf["limits"] = {"d_max_m": float(spec.d_max_m)}
    return dumps(conf)


def _name16(name: str) -> str:
    """A thimble name cut to the 16 bytes of UTF-8 the protocol carries."""
    return name.encode()[:16].decode(errors="ignore")


def _emulator_table(spec: ThimbleSpec) -> dict[str, Any]:
    """``[hardware.emulator]`` of one emulated thimble: its seed and, when set, its finger and
    its truth file (an absolute path: the config's folder is not the caller's)."""
    out: dict[str, Any] = {"seed": spec.seed, "faults_file": ""}
    if spec.finger_stiffness_n_m is not None:
        out["finger_stiffness_n_m"] = float(spec.finger_stiffness_n_m)
    if spec.truth_file is not None:
        out["truth_file"] = Path(spec.truth_file).absolute().as_posix()
    return out


def rig_toml(specs: list[ThimbleSpec], workdir: Path, prefix: str = DEFAULT_PREFIX) -> str:
    """One-Pi rig: the ``[[thimbles]]`` config of one emulated service serving every spec on
    one loopback port (the first spec's), thimble k on ADC input k and PCA9685 channels
    4k..4k+2, each with its own calibration file in ``workdir``."""
    thimbles: list[dict[str, Any]] = []
    for k, spec in enumerate(specs):
        entry: dict[str, Any] = {
            "calibration_path": (workdir / f"calibration-{spec.device_id}.json").as_posix(),
            "device": {"id": spec.device_id, "name": _name16(spec.name)},
            "hardware": {"adc": {"channel": k},
                         "servos": {"channels": [4 * k, 4 * k + 1, 4 * k + 2]},
                         "emulator": _emulator_table(spec)},
        }
        if spec.d_max_m is not None:
            entry["limits"] = {"d_max_m": float(spec.d_max_m)}
        thimbles.append(entry)
    return dumps({
        "rates": {"loop_hz": 100.0},
        "links": [{"type": "zenoh", "mode": "peer", "connect": [],
                   "listen": [specs[0].endpoint], "prefix": prefix,
                   "multicast_scouting": False, "security": "none"}],
        "hardware": {"backend": "emulated"},
        "thimbles": thimbles,
    })


class ThimbleServices:
    """Start, watch and stop emulated thimble device services (one process each).

    A context manager: leaving it stops every process (SIGTERM, then SIGKILL after
    ``stop_timeout`` s). ``workdir`` holds the configs and each process's log
    (``<name>.log``); a temporary folder by default. ``keys_dir``: a `thimble-host keys`
    directory: each thimble then runs with mutual TLS and its ACL, with the credentials of
    ``devices/<name>/`` (``keys issue <name>`` first), and :attr:`endpoints` are ``tls/``.
    Each emulated thimble writes its ground truth to :attr:`truth_paths` (a spec's
    ``truth_file``, else ``<workdir>/thimble-<id>.truth.csv``); :meth:`start` first removes
    what an earlier run left there, so that a report never reads another run's truth.
    """

    def __init__(self, specs: list[ThimbleSpec], *, workdir: Path | None = None,
                 prefix: str = DEFAULT_PREFIX, stop_timeout: float = 3.0,
                 verbose: bool = False, calibrate: bool = True,
                 keys_dir: Path | None = None, one_process: bool = False) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names) or len({s.device_id for s in specs}) != len(specs):
            raise ServiceError(f"thimble specs {specs}: names and device ids must be unique")
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="thimbles-")
            self.workdir = Path(self._tmp.name).absolute()
        else:
            # absolute: the device configs name their calibration by this path, and a
            # relative one would be resolved again against the config's own folder
            self.workdir = Path(workdir).absolute()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.stop_timeout = stop_timeout
        self.verbose = verbose
        self.calibrate = calibrate
        self.keys_dir = Path(keys_dir).expanduser() if keys_dir is not None else None
        if self.keys_dir is not None:
            for spec in specs:
                d = self.keys_dir / "devices" / spec.name
                if not all((d / f).is_file() for f in ("ca.pem", "cert.pem", "key.pem")):
                    raise ServiceError(f"no credentials for thimble {spec.name!r} in {d}: run "
                                       f"`thimble-host keys issue {spec.name} --dir "
                                       f"{self.keys_dir}`")
        # --- one-Pi rig: every thimble in one `pi-thimble run` ([[thimbles]]), as on the lab's
        # Pi (plain TCP on loopback; with keys_dir each thimble keeps its own process and
        # certificate); per-thimble stop_one / kill_one then refuse ---
        self.one_process = one_process and keys_dir is None and 1 < len(specs) <= 4
        shared_port = free_port() if self.one_process else 0
        # --- end one-Pi rig ---
        self.specs = [s if s.port else dataclasses.replace(s, port=shared_port or free_port())
                      for s in specs]
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, IO[bytes]] = {}

    # -- lifecycle
    def start(self) -> ThimbleServices:
        """Launch every service process (does not wait for them: see the host's clients)."""
        for path in self.truth_paths.values():  # an earlier run's truth is not this run's
            path.unlink(missing_ok=True)
        try:
            if self.calibrate:
                self.calibrate_all()
            if self.one_process:  # one-Pi rig
                self._start_rig()
                return self
            for s in self.specs:
                self.start_one(s)
        except BaseException:
            self.stop()
            raise
        return self

    def _config_path(self, spec: ThimbleSpec) -> Path:
        cfg = self.workdir / f"{spec.name}.toml"
        tls = self.keys_dir / "devices" / spec.name if self.keys_dir is not None else None
        cfg.write_text(service_toml(spec, self.workdir / f"calibration-{spec.device_id}.json",
                                    self.prefix, tls))
        return cfg

    # --- one-Pi rig --------------------------------------------------------------------------
    RIG_KEY = "thimbles"  #: the one process's name in the process table

    def _rig_config_path(self) -> Path:
        cfg = self.workdir / f"{self.RIG_KEY}.toml"
        cfg.write_text(rig_toml(self.specs, self.workdir, self.prefix))
        return cfg

    def _start_rig(self) -> None:
        cfg = self.workdir / f"{self.RIG_KEY}.toml"
        if not cfg.exists():
            cfg = self._rig_config_path()
        proc = self._spawn(self.RIG_KEY, cfg, "the thimble service")
        log.info("one thimble service for %s started: pid %d, %s",
                 ", ".join(f"{s.name} (id {s.device_id})" for s in self.specs), proc.pid,
                 self.specs[0].endpoint)

    def _spawn(self, key: str, cfg: Path, what: str) -> subprocess.Popen[bytes]:
        """``pi-thimble run --hardware emulated --config cfg``, logging to ``<key>.log``; the
        process and its log are kept under ``key`` (stopped and closed in stop)."""
        logf = open(self.workdir / f"{key}.log", "ab")  # noqa: SIM115 - closed in stop
        cmd = [sys.executable, "-m", "pi_thimble.cli"] + (["-v"] if self.verbose else []) + [
            "run", "--hardware", "emulated", "--config", str(cfg)]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env)
        except OSError as exc:
            logf.close()
            raise ServiceError(f"cannot start {what}: {exc}") from exc
        self._procs[key] = proc
        self._logs[key] = logf
        return proc

    def _key(self, name: str) -> str:
        return self.RIG_KEY if self.one_process else name
    # --- end one-Pi rig -----------------------------------------------------------------------

    def calibrate_all(self, timeout: float = 30.0) -> None:
        """Calibrate every emulated FSR as a lab would (``pi-thimble calibrate
        --non-interactive``: known weights, log-log fit), all at once; the calibration file
        lands in the work folder where the service's config points."""
        procs = []
        rig_cfg = self._rig_config_path() if self.one_process else None
        for spec in self.specs:
            if rig_cfg is not None:  # one-Pi rig: the thimble of the shared config
                cfg = rig_cfg
                sel = ["--thimble", spec.name]
            else:
                cfg = self._config_path(spec)
                sel = []
            cmd = [sys.executable, "-m", "pi_thimble.cli", "calibrate", "--config", str(cfg),
                   "--hardware", "emulated", "--non-interactive", "--force", *sel]
            procs.append((spec, subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                                 stderr=subprocess.STDOUT,
                                                 stdin=subprocess.DEVNULL)))
        for spec, p in procs:
            try:
                out, _ = p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
                raise ServiceError(f"calibration of thimble {spec.name} timed out") from None
            if p.returncode != 0:
                raise ServiceError(f"calibration of thimble {spec.name} failed "
                                   f"(exit {p.returncode}): {out.decode(errors='replace')[-500:]}")
            log.info("thimble %s calibrated", spec.name)

    def start_one(self, spec: ThimbleSpec) -> None:
        cfg = self._config_path(spec)
        proc = self._spawn(spec.name, cfg, f"thimble service {spec.name}")
        log.info("thimble service %s (id %d) started: pid %d, %s", spec.name, spec.device_id,
                 proc.pid, spec.endpoint)

    def alive(self, name: str) -> bool:
        p = self._procs.get(self._key(name))
        return p is not None and p.poll() is None

    def pid(self, name: str) -> int | None:
        p = self._procs.get(self._key(name))
        return None if p is None else p.pid

    def log_text(self, name: str) -> str:
        path = self.workdir / f"{self._key(name)}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop_one(self, name: str, *, sig: int = signal.SIGTERM) -> int | None:
        """Stop one process (``sig`` first, then SIGKILL); returns its exit code."""
        if self.one_process and name != self.RIG_KEY:
            raise ServiceError(f"thimble {name!r} runs in the one service of every thimble: "
                               "stop() them together (or use one_process=False)")
        p = self._procs.pop(name, None)
        if p is None:
            return None
        if p.poll() is None:
            try:
                p.send_signal(sig)
                p.wait(self.stop_timeout)
            except subprocess.TimeoutExpired:
                log.warning("thimble service %s did not stop on signal %d: killing it", name,
                            sig)
                p.kill()
                p.wait(self.stop_timeout)
            except ProcessLookupError:
                pass
        f = self._logs.pop(name, None)
        if f is not None:
            f.close()
        return p.returncode

    def kill_one(self, name: str) -> int | None:
        """Kill one process at once (SIGKILL: no safe-pose ramp, as a crashed Pi)."""
        return self.stop_one(name, sig=signal.SIGKILL)

    def stop(self) -> dict[str, int | None]:
        """Stop every process still running; returns the exit codes by name."""
        codes = {}
        for name in list(self._procs):
            codes[name] = self.stop_one(name)
        return codes

    def close(self) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> ThimbleServices:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def truth_paths(self) -> dict[str, Path]:
        """Where each emulated thimble writes its ground truth, by thimble name (the file
        appears at the thimble's first State; docs/device.md)."""
        return {s.name: Path(s.truth_file).absolute() if s.truth_file is not None
                else self.workdir / f"thimble-{s.device_id}.truth.csv" for s in self.specs}

    @property
    def endpoints(self) -> list[str]:
        if self.keys_dir is not None:
            return [tls_endpoint(s.endpoint) for s in self.specs]
        return list(dict.fromkeys(s.endpoint for s in self.specs))  # one with one_process


def host_zenoh_config(endpoints: list[str], keys_dir: Path | None = None) -> zenoh.Config:
    """A peer config that connects to every device endpoint; no listener, no multicast.

    keys_dir: a `thimble-host keys` directory: mutual TLS as ``pt-host`` with the host's
    access control (states only from the directory's thimble certificates).
    """
    if keys_dir is not None:
        import argparse


        ap = argparse.ArgumentParser()
        add_zenoh_arguments(ap)
        argv = ["--tls-dir", str(keys_dir)] + [a for e in endpoints for a in ("--connect", e)]
        return config_from(ap.parse_args(argv), {"mode": "peer", "listen": []})
    return make_config(mode="peer", connect=endpoints, listen=(), multicast_scouting=False)


def wait_for(predicate: Callable[[], bool], timeout: float, poll: float = 0.02) -> bool:
    """Poll ``predicate()`` until true or ``timeout`` [s] passed; returns its last value."""
    end = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(poll)


def open_clients(session: zenoh.Session, specs: list[ThimbleSpec], prefix: str = DEFAULT_PREFIX,
                 stale_after: float = 0.15, timeout: float = 20.0) -> dict[str, ThimbleClient]:
    """One ThimbleClient per spec over a shared Zenoh session; waits for every first state
    (RuntimeError names the missing ones)."""
    clients: dict[str, ThimbleClient] = {}
    try:
        for s in specs:
            link = ZenohLink(session, prefix, "host", s.device_id)
            clients[s.name] = ThimbleClient(link, stale_after=stale_after, owns_link=True)

        def ready() -> bool:
            for c in clients.values():  # a thimble of another protocol version: refused
                problem = c.version_problem()
                if problem is not None:
                    raise VersionMismatchError(problem)
            return all(c.state() is not None for c in clients.values())

        if not wait_for(ready, timeout):
            missing = [n for n, c in clients.items() if c.state() is None]
            raise RuntimeError(f"no state from thimble(s) {missing} within {timeout:g} s")
        for c in clients.values():  # the version from each thimble's Info
            c.check_version(1.0)
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients
