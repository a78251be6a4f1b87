"""Fixtures for hardware-in-the-loop tests: the real device service in its own process over the
emulator, and a real Zenoh host peer in the test process (loopback only, scouting off).

Every process a test starts is stopped in a ``finally`` by its own handle: SIGTERM first, then
kill if it does not exit in time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pi_thimble.net import free_port as _free_port
from pi_thimble.protocol import Command, CommandMode, State

PREFIX = "hil"


@pytest.fixture
def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    return _free_port()


#: the finger these device tests assume (500 N/m beyond 0.5 mm, still); the emulator's own
#: default draws it from the seed
NOMINAL_FINGER = ("finger_stiffness_n_m = 500.0\ncontact_gap_m = 0.0005\nfinger_motion_m = 0.0\n"
                  "finger_damping_n_s_m = 0.0")


def service_toml(port: int, tmp: Path, *, device_id: int = 3, loop_hz: float = 100.0,
                 watchdog_s: float = 0.05, force_cap_n: float = 1.8, seed: int = 7,
                 extra: str = "", prefix: str = PREFIX, mode: str = "peer",
                 connect: tuple[str, ...] = (), listen: bool = True,
                 safe_ramp_s: float = 0.04, calibration_path: Path | None = None,
                 finger: str = NOMINAL_FINGER) -> str:
    """The device config of one emulated service. ``listen``: listen on ``port`` (a client
    cannot); ``connect``: endpoints to connect to (a router); ``finger``: the emulator's finger
    fields (these tests check the device's mechanics and bounds on a known finger; "" lets the
    seed draw it)."""
    cal = calibration_path if calibration_path is not None else tmp / "calibration.json"
    lis = json.dumps([f"tcp/127.0.0.1:{port}"] if listen and mode != "client" else [])
    return f"""
calibration_path = "{cal}"
[device]
id = {device_id}
name = "hil"
[rates]
loop_hz = {loop_hz}
[safety]
watchdog_s = {watchdog_s}
safe_ramp_s = {safe_ramp_s}
retry_backoff_s = [0.05, 0.1, 0.2]
[[links]]
type = "zenoh"
mode = "{mode}"
listen = {lis}
connect = {json.dumps(list(connect))}
prefix = "{prefix}"
[hardware]
backend = "emulated"
[hardware.emulator]
seed = {seed}
faults_file = "{tmp / 'faults.json'}"
status_file = "{tmp / 'status.json'}"
{finger}
[limits]
force_cap_n = {force_cap_n}
{extra}
"""


@dataclass
class Service:
    """A running `pi-thimble run --hardware emulated` process."""

    proc: subprocess.Popen[bytes]
    endpoint: str
    tmp: Path
    device_id: int
    log_path: Path

    @property
    def faults_file(self) -> Path:
        return self.tmp / "faults.json"

    @property
    def status_file(self) -> Path:
        return self.tmp / "status.json"

    def set_faults(self, **switches: Any) -> None:
        """Write the faults file (the whole set; missing switches off)."""
        from pi_thimble.emulator.device import write_faults

        write_faults(self.faults_file, **switches)

    def status(self) -> dict[str, Any]:
        """The emulator's physics status (pose, true force) as last written."""
        for _ in range(50):
            try:
                return json.loads(self.status_file.read_text())
            except (FileNotFoundError, ValueError):
                time.sleep(0.02)
        raise AssertionError("no emulator status file")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait; kill if it does not exit. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        return int(self.proc.returncode)

    def kill(self) -> float:
        """SIGKILL (a crashed Pi: no safe-pose ramp); returns the monotonic time of the kill."""
        t = time.monotonic()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10.0)
        return t

    def restart(self) -> float:
        """Start the same service again (same config: device id, endpoint, files) after it
        stopped; returns the monotonic time of the start."""
        if self.proc.poll() is None:
            raise AssertionError("restart() of a service that is still running")
        t = time.monotonic()
        self.proc = _spawn_service(self.tmp / "device.toml", self.log_path)
        return t

    def applied_commands(self) -> int | None:
        """Commands applied, from the service's own exit log line (after stop())."""
        import re

        m = re.findall(r"(\d+) commands applied", self.log())
        return int(m[-1]) if m else None


def _spawn_service(cfg: Path, log_path: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "ab") as logf:
        return subprocess.Popen(
            [sys.executable, "-m", "pi_thimble.cli", "run", "--hardware", "emulated",
             "--config", str(cfg)],
            stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)


def start_service(tmp: Path, **kw: Any) -> Service:
    port = kw.pop("port", None) or _free_port()
    tmp.mkdir(parents=True, exist_ok=True)
    cfg = tmp / "device.toml"
    cfg.write_text(service_toml(port, tmp, **kw))
    log_path = tmp / "service.log"
    proc = _spawn_service(cfg, log_path)
    return Service(proc, f"tcp/127.0.0.1:{port}", tmp, kw.get("device_id", 3), log_path)


@pytest.fixture
def service_factory(tmp_path: Path) -> Iterator[Callable[..., Service]]:
    """start(**config) → a running service; every one is stopped at the end of the test."""
    started: list[Service] = []

    def start(**kw: Any) -> Service:
        s = start_service(tmp_path / f"svc{len(started)}", **kw)
        started.append(s)
        return s

    try:
        yield start
    finally:
        for s in started:
            s.stop()


@dataclass
class Host:
    """The host's side: a Zenoh host link that records every State with its arrival time."""

    link: Any
    session: Any
    device_id: int
    states: list[tuple[float, State]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    seq: int = 0

    def on_message(self, msg: Any) -> None:
        if isinstance(msg, State):
            t = time.monotonic()
            with self.lock:
                self.states.append((t, msg))

    def snapshot(self) -> list[tuple[float, State]]:
        with self.lock:
            return list(self.states)

    def latest(self) -> State | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def wait_for(self, pred: Callable[[State], bool], timeout: float = 5.0,
                 since: float | None = None) -> State:
        """The first State (arrived after ``since``) that satisfies pred, or AssertionError."""
        deadline = time.monotonic() + timeout
        i = 0
        while True:
            with self.lock:
                items = self.states[i:]
                i = len(self.states)
            for t, st in items:
                if (since is None or t >= since) and pred(st):
                    return st
            if time.monotonic() > deadline:
                last = self.latest()
                raise AssertionError(f"no matching State within {timeout} s; last: {last}")
            time.sleep(0.005)

    def command(self, alpha: float = 0.0, beta: float = 0.0, d: float = 0.0,
                ttl: float = 1.0, **kw: Any) -> Command:
        self.seq += 1
        st = self.latest()
        c = Command(device_id=kw.pop("device_id", self.device_id), seq=kw.pop("seq", self.seq),
                    t_host=kw.pop("t_host", time.monotonic()), alpha=alpha, beta=beta, d=d,
                    ttl=ttl, mode=kw.pop("mode", CommandMode.POSE),
                    epoch=kw.pop("epoch", st.epoch if st is not None else 0), **kw)
        self.link.send(c)
        return c

    def hold(self, rate_hz: float = 100.0, **pose: Any) -> Commander:
        """A Commander sending ``pose`` at ``rate_hz`` (use as a context manager)."""
        return Commander(self, rate_hz, **pose)

    def put_raw(self, payload: bytes) -> None:
        """Put raw bytes on this device's command key (for malformed frames)."""
        self.session.put(f"{PREFIX}/thimble/{self.device_id}/cmd", payload)


@pytest.fixture
def host_factory() -> Iterator[Callable[[Service], Host]]:
    """connect(service) → a Host connected to it and already receiving States."""
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    links: list[Any] = []

    def connect(svc: Service, timeout: float = 30.0) -> Host:
        h = Host(link=None, session=None, device_id=svc.device_id)
        link = ZenohLink(make_config(mode="peer", connect=[svc.endpoint]), prefix=PREFIX,
                         role="host", device_id=svc.device_id, on_message=h.on_message)
        links.append(link)
        h.link, h.session = link, link.session
        deadline = time.monotonic() + timeout
        while h.latest() is None:
            if not svc.alive():
                raise AssertionError(f"service exited ({svc.proc.returncode}):\n{svc.log()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no State from the service within {timeout} s:\n"
                                     f"{svc.log()}")
            time.sleep(0.02)
        return h

    try:
        yield connect
    finally:
        for link in links:
            link.close()


class Commander:
    """Sends one pose at a fixed rate on a thread (an operator that holds still)."""

    def __init__(self, host: Host, rate_hz: float = 100.0, **pose: Any) -> None:
        self.host = host
        self.period = 1.0 / rate_hz
        self.pose = pose
        self.last: Command | None = None
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self.last = self.host.command(**self.pose)
            self.sent += 1
            t_next += self.period
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def __enter__(self) -> Commander:
        self._thread.start()
        return self

    def stop(self) -> Command | None:
        """Stop sending; return the last command sent."""
        self._stop.set()
        self._thread.join(2.0)
        return self.last

    def __exit__(self, *exc: object) -> None:
        self.stop()



# ============================================================================ the suite
#
# Real processes only: device services (above), `thimble-host run` (the host, MuJoCo team),
# `thimble-host router`, `python -m host.ops.faultlink`; an independent Zenoh observer in the test.
# THIMBLE_HIL=pi points the "thumb" at a real thimble on a Pi (THIMBLE_HIL_ENDPOINT,
# THIMBLE_HIL_DEVICE, THIMBLE_HIL_PREFIX); see hil_tests/README.md.

HIL_TARGET = os.environ.get("THIMBLE_HIL", "emulator").strip().lower() or "emulator"
ON_PI = HIL_TARGET == "pi"
#: the Zenoh prefix of the team's thimbles (a real Pi runs the shipped default "pt")
TEAM_PREFIX = os.environ.get("THIMBLE_HIL_PREFIX", "pt" if ON_PI else PREFIX)
#: HIL service config of the team's emulated thimbles: watchdog 50 ms (the default) and a
#: 20 ms safe ramp, so that SAFE and the safe pose are reached within 50 + 20 ms (+ one 10 ms
#: period before the State that shows it) of the last command: within 100 ms (docs/device.md,
#: safety rules)
TEAM_WATCHDOG_S = 0.05
TEAM_SAFE_RAMP_S = 0.02
PULSE_LIMITS_US = (1000.0, 2000.0)  # [limits] pulse_min_us, pulse_max_us (defaults)


def pi_skip(reason: str) -> None:
    """Skip on a real Pi with the reason (the check needs the emulator's internals)."""
    if ON_PI:
        pytest.skip(f"THIMBLE_HIL=pi: {reason}")


@dataclass
class Thimble:
    """One thimble of the team: name (operator finger), device id, endpoint, and its
    emulated service (None for a real one on a Pi)."""

    name: str
    device_id: int
    endpoint: str
    service: Service | None = None

    @property
    def emulated(self) -> bool:
        return self.service is not None


def _calibrate(cfgs: list[Path]) -> None:
    """`pi-thimble calibrate --non-interactive` for each config, all at once (as
    ThimbleServices does: the emulated FSRs get a lab calibration)."""
    procs = [subprocess.Popen([sys.executable, "-m", "pi_thimble.cli", "calibrate", "--config",
                               str(c), "--hardware", "emulated", "--non-interactive", "--force"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              stdin=subprocess.DEVNULL) for c in cfgs]
    for p in procs:
        try:
            out, _ = p.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            raise AssertionError("calibration timed out") from None
        assert p.returncode == 0, out.decode(errors="replace")


@pytest.fixture
def team_factory(tmp_path: Path) -> Iterator[Callable[..., list[Thimble]]]:
    """start(**service config) → [thumb, index] thimbles, running and calibrated.

    On the emulator both are services started here (ids 1 and 2); with THIMBLE_HIL=pi the
    thumb is the real thimble and the index an emulated one. Every service started is stopped
    at the end (also those restarted by the test)."""
    started: list[Service] = []

    def start(**kw: Any) -> list[Thimble]:
        kw = {"watchdog_s": TEAM_WATCHDOG_S, "safe_ramp_s": TEAM_SAFE_RAMP_S,
              "prefix": TEAM_PREFIX, "force_cap_n": 4.0, **kw}
        if ON_PI:
            ep = os.environ.get("THIMBLE_HIL_ENDPOINT", "")
            if not ep:
                pytest.fail("THIMBLE_HIL=pi needs THIMBLE_HIL_ENDPOINT=tcp/<pi>:7447")
            dev = int(os.environ.get("THIMBLE_HIL_DEVICE", "1"))
            wanted = [("index", dev + 1 if dev < 0xFFFF else dev - 1)]
            team = [Thimble("thumb", dev, ep)]
        else:
            wanted = [("thumb", 1), ("index", 2)]
            team = []
        cfgs = []
        for name, ident in wanted:
            d = tmp_path / f"{name}"
            d.mkdir(parents=True, exist_ok=True)
            port = _free_port()
            cfg = d / "device.toml"
            cfg.write_text(service_toml(port, d, device_id=ident, seed=10 + ident, **kw))
            cfgs.append((name, ident, port, d, cfg))
        _calibrate([c[4] for c in cfgs])
        for name, ident, port, d, cfg in cfgs:
            svc = Service(_spawn_service(cfg, d / "service.log"), f"tcp/127.0.0.1:{port}", d,
                          ident, d / "service.log")
            started.append(svc)
            team.append(Thimble(name, ident, svc.endpoint, svc))
        return sorted(team, key=lambda t: t.name != "thumb")

    try:
        yield start
    finally:
        for s in started:
            s.stop()


class Observer:
    """An independent Zenoh session that records every State under ``<prefix>/thimble/*``
    with its arrival time (host monotonic), decoded; it never publishes."""

    def __init__(self, connect: list[str], prefix: str = TEAM_PREFIX,
                 mode: str = "peer") -> None:
        import zenoh
        from pi_thimble.zenoh_config import make_config

        self.lock = threading.Lock()
        self.states: dict[int, list[tuple[float, State]]] = {}
        self.bad = 0
        self.session = zenoh.open(make_config(mode=mode, connect=connect))
        self.sub = self.session.declare_subscriber(f"{prefix}/thimble/*/state", self._on)

    def _on(self, sample: Any) -> None:
        from pi_thimble.protocol import ProtocolError, decode

        t = time.monotonic()
        try:
            st = decode(sample.payload.to_bytes())
        except ProtocolError:
            self.bad += 1
            return
        if isinstance(st, State):
            with self.lock:
                self.states.setdefault(st.device_id, []).append((t, st))

    def of(self, device_id: int, since: float | None = None) -> list[tuple[float, State]]:
        with self.lock:
            xs = list(self.states.get(device_id, ()))
        return xs if since is None else [x for x in xs if x[0] >= since]

    def wait_for(self, device_id: int, pred: Callable[[State], bool], timeout: float,
                 since: float | None = None) -> tuple[float, State]:
        """The first (t_rx, State) of the device (arrived after ``since``) with pred."""
        deadline = time.monotonic() + timeout
        i = 0
        while True:
            xs = self.of(device_id)
            for t, st in xs[i:]:
                if (since is None or t >= since) and pred(st):
                    return t, st
            i = len(xs)
            if time.monotonic() > deadline:
                last = xs[-1][1] if xs else None
                raise AssertionError(f"device {device_id}: no matching State within "
                                     f"{timeout} s; last: {last}")
            time.sleep(0.005)

    def close(self) -> None:
        for x in (self.sub, self.session):
            try:
                (x.undeclare if x is self.sub else x.close)()
            except Exception:  # noqa: BLE001 - closing twice is fine
                pass


@pytest.fixture
def observer_factory() -> Iterator[Callable[..., Observer]]:
    """open(connect endpoints, prefix=..., mode=...) → an Observer; closed at the end."""
    made: list[Observer] = []

    def open_(connect: list[str], **kw: Any) -> Observer:
        o = Observer(connect, **kw)
        made.append(o)
        return o

    try:
        yield open_
    finally:
        for o in made:
            o.close()


def _popen(cmd: list[str], log_path: Path, *, stdout_path: Path | None = None
           ) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "ab") as err:
        if stdout_path is None:
            return subprocess.Popen(cmd, stdout=err, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env)
        with open(stdout_path, "ab") as out:
            return subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                    env=env)


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 15.0
          ) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return int(proc.returncode)


@dataclass
class HostRun:
    """A `thimble-host run` process (the host: operator, controller at 1 kHz, MuJoCo team,
    thimble clients) and its outputs."""

    proc: subprocess.Popen[bytes]
    out_path: Path
    log_path: Path
    record: Path | None
    t_start: float

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def kill(self) -> float:
        """SIGKILL the host; returns the monotonic time just before the signal."""
        t = time.monotonic()
        self.proc.kill()
        self.proc.wait(10.0)
        return t

    def wait(self, timeout: float) -> dict[str, Any]:
        """Wait for a normal end; the run's JSON summary (AssertionError with its log if
        it failed)."""
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
            raise AssertionError(f"thimble-host run did not end within {timeout} s:\n"
                                 f"{self.log()[-3000:]}") from None
        out = self.out_path.read_text(errors="replace")
        assert rc == 0, f"thimble-host run exited {rc}:\n{self.log()[-3000:]}\n{out[-2000:]}"
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        assert lines, f"no JSON summary:\n{out[-2000:]}\n{self.log()[-2000:]}"
        return json.loads(lines[-1])

    def metrics(self) -> tuple[dict[str, Any], dict[str, list[tuple[float, Any]]]]:
        """The host's own (iv) metrics of its recording (object_dropped, place_error, ...)
        and the recording itself."""
        from host.experiments import session_report
        from host.recording.recorder import read_recording

        assert self.record is not None and self.record.exists(), "no recording"
        rec = read_recording(self.record)
        return session_report.metrics(session_report.series(rec)), rec


@pytest.fixture
def host_run_factory(tmp_path: Path) -> Iterator[Callable[..., HostRun]]:
    """start(team or endpoints, duration=S, record=True, mode=None, phases=None, extra=[])
    → HostRun.

    The host connects to the given endpoints (``--connect``) with the team's thimble ids and
    prefix; ``phases`` is its ``--phases`` (SHORT_PLAN unless given; None: the default plan);
    every run is stopped (SIGTERM, then SIGKILL) at the end."""
    runs: list[HostRun] = []

    def start(team: list[Thimble], *, connect: list[str] | None = None,
              duration: float | None = None, record: bool = True, mode: str | None = None,
              prefix: str = TEAM_PREFIX, phases: str | None = SHORT_PLAN,
              extra: tuple[str, ...] = ()) -> HostRun:
        k = len(runs)
        rec = tmp_path / f"run{k}.mcap" if record else None
        eps = connect if connect is not None else [t.endpoint for t in team]
        cmd = [sys.executable, "-m", "host.cli.main", "run", "--json", "--prefix", prefix,
               "--thimbles", ",".join(f"{t.name}={t.device_id}" for t in team)]
        for ep in eps:
            cmd += ["--connect", ep]
        if mode is not None:
            cmd += ["--mode", mode]
        if duration is not None:
            cmd += ["--duration", str(duration)]
        if phases is not None:
            cmd += ["--phases", phases]
        # the tests judge the recording themselves (HostRun.metrics): no figures drawn
        cmd += ["--record", str(rec), "--no-figures"] if rec is not None else ["--no-record"]
        cmd += list(extra)
        out, log_path = tmp_path / f"run{k}.out", tmp_path / f"run{k}.log"
        r = HostRun(_popen(cmd, log_path, stdout_path=out), out, log_path, rec,
                    time.monotonic())
        runs.append(r)
        return r

    try:
        yield start
    finally:
        for r in runs:
            _stop(r.proc, signal.SIGINT, 20.0)


@dataclass
class Proc:
    """A helper process (router, fault link) with its log."""

    proc: subprocess.Popen[bytes]
    log_path: Path
    args: list[str]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def kill(self) -> float:
        t = time.monotonic()
        self.proc.kill()
        self.proc.wait(10.0)
        return t

    def restart(self) -> float:
        assert self.proc.poll() is not None, "restart() of a running process"
        t = time.monotonic()
        self.proc = _popen(self.args, self.log_path)
        return t

    def stop(self, timeout: float = 15.0) -> int:
        return _stop(self.proc, signal.SIGTERM, timeout)


@pytest.fixture
def proc_factory(tmp_path: Path) -> Iterator[Callable[..., Proc]]:
    """start(name, argv) → Proc (``python -m`` argv); every one stopped at the end."""
    procs: list[Proc] = []

    def start(name: str, argv: list[str]) -> Proc:
        args = [sys.executable, "-m", *argv]
        p = Proc(_popen(args, tmp_path / f"{name}.log"), tmp_path / f"{name}.log", args)
        procs.append(p)
        return p

    try:
        yield start
    finally:
        for p in procs:
            p.stop()


@pytest.fixture
def free_port_factory() -> Callable[[], int]:
    """A new free loopback TCP port on each call."""
    return _free_port


class StatusWatch:
    """Samples the emulator's status files (what the emulated servo chips received) on a
    thread, every ``period`` [s]."""

    def __init__(self, services: list[Service], period: float = 0.05) -> None:
        self.services = services
        self.period = period
        self.samples: dict[int, list[dict[str, Any]]] = {s.device_id: [] for s in services}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            for s in self.services:
                try:
                    self.samples[s.device_id].append(json.loads(s.status_file.read_text()))
                except (FileNotFoundError, ValueError):
                    pass

    def stop(self) -> dict[int, list[dict[str, Any]]]:
        self._stop.set()
        self._thread.join(2.0)
        return self.samples


def pulses_within(pulses: Any, lo: float = PULSE_LIMITS_US[0], hi: float = PULSE_LIMITS_US[1]
                  ) -> bool:
    """Every pulse (None: the channel not driven) within [lo, hi] µs."""
    return all(p is None or lo - 1e-6 <= float(p) <= hi + 1e-6 for p in pulses)


def state_within_limits(st: State, tilt_max: float = 0.5235987755982988,
                        d_max: float = 0.005) -> bool:
    """A State's applied pose and pulses within the device's [limits] (the defaults)."""
    return (abs(st.alpha) <= tilt_max + 1e-6 and abs(st.beta) <= tilt_max + 1e-6
            and -1e-9 <= st.d <= d_max + 1e-9 and pulses_within(st.pulses_us))


#: the plan of the HIL host runs (`thimble-host run --phases`): the default pick and place
#: with shorter phases, 8.5 s instead of 13.5 s (approach and close: the grasp still settles)
SHORT_PLAN = "approach=0.5,close=2.5,lift=1.5,carry=2,place=1.5,open=0.5"

#: the scripted pick and place as docs/session.md states it: lift 8 cm, carry (+10, +5) cm
#: (the same distances in any phase durations)
PLANNED_LIFT_M = 0.08
PLANNED_CARRY_M = (0.10, 0.05, 0.0)


def object_outcome(rec: dict[str, list[tuple[float, Any]]]) -> dict[str, float]:
    """The object's own track (MuJoCo's pose of the box, /sim/object) judged against the
    documented plan, without the project's metrics: ``lift_m`` (highest above the start),
    ``place_error_m`` (final displacement against the planned carry: an object dropped on
    the way lands short of the place), and ``carry_sag_m`` (how far below the planned lift it
    hung while carried, from the first to the last sample above 75 % of the lift).
    AssertionError when the recording has no object track."""
    track = rec.get("/sim/object", [])
    assert len(track) > 100, f"the recording has {len(track)} object samples"
    z0 = float(track[0][1]["position"][2])
    zs = [float(m["position"][2]) - z0 for _, m in track]
    up = [i for i, z in enumerate(zs) if z >= 0.75 * PLANNED_LIFT_M]
    p0, p1 = track[0][1]["position"], track[-1][1]["position"]
    return {"lift_m": max(zs),
            "place_error_m": sum((float(b) - float(a) - c) ** 2 for a, b, c in
                                 zip(p0, p1, PLANNED_CARRY_M, strict=True)) ** 0.5,
            "carry_sag_m": (PLANNED_LIFT_M - min(zs[up[0]:up[-1] + 1])) if up else math.inf}


@pytest.fixture
def hil() -> Any:
    """The suite's helpers and settings (tests cannot import conftest under importlib mode)."""
    import types

    return types.SimpleNamespace(
        on_pi=ON_PI, prefix=TEAM_PREFIX, pi_skip=pi_skip, pulses_within=pulses_within,
        state_within_limits=state_within_limits, StatusWatch=StatusWatch,
        watchdog_s=TEAM_WATCHDOG_S, safe_ramp_s=TEAM_SAFE_RAMP_S, object_outcome=object_outcome,
        planned_lift_m=PLANNED_LIFT_M, short_plan=SHORT_PLAN)
