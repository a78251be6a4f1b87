"""Security, hardware in the loop: the real `pi-thimble run --hardware emulated` process with
mutual TLS and its access-control list on tls/127.0.0.1; the host in this process.

Checked at the emulated servo chip (the emulator's status file: the PCA9685's pulses) and in
the service's own count of applied commands: an authorised host (CN pt-host) commands the
thimble; a peer without a certificate, with another CA's certificate, with an expired host
certificate, with the thimble's own certificate or with another thimble's cannot get a single
command to the servos, neither by puts on the command key nor as info-query payloads (their
queries get no reply at all: the device's and the router's access-control lists let only the
host's and the router's queries in), directly and through `thimble-host router`. No key
material appears in the service's log.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pi_thimble import zenoh_config
from pi_thimble.protocol import Command, CommandMode, Mode, State, decode, encode
from pi_thimble.security import TlsFiles

PREFIX = "sec"
DEVICE_ID = 3


def _helpers() -> Any:
    name = "_security_pki"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "tests" / "security" / "_pki.py"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return sys.modules[name]


H = _helpers()


def device_toml(tmp: Path, endpoint: str, creds: Path, *, connect: str = "",
                command_from: str = '"pt-host"', mode: str = "peer") -> str:
    listen = f'"{endpoint}"' if endpoint else ""
    conn = f'"{connect}"' if connect else ""
    return f"""
calibration_path = "{tmp / 'calibration.json'}"
[device]
id = {DEVICE_ID}
name = "sec"
[rates]
loop_hz = 100.0
[[links]]
type = "zenoh"
mode = "{mode}"
listen = [{listen}]
connect = [{conn}]
prefix = "{PREFIX}"
security = "mtls"
[links.tls]
ca = "{creds / 'ca.pem'}"
cert = "{creds / 'cert.pem'}"
key = "{creds / 'key.pem'}"
[links.acl]
enabled = true
command_from = [{command_from}]
[hardware]
backend = "emulated"
[hardware.emulator]
seed = 5
status_file = "{tmp / 'status.json'}"
"""


class Device:
    """The service process; stopped (SIGTERM, then kill) by the fixture."""

    def __init__(self, tmp: Path, creds: Path, *, router: str = "") -> None:
        self.tmp = tmp
        self.endpoint = "" if router else f"tls/127.0.0.1:{H.free_port()}"
        cfg = tmp / "device.toml"
        cfg.write_text(device_toml(tmp, self.endpoint, creds, connect=router,
                                   command_from='"pt-host", "pt-router-lab"' if router
                                   else '"pt-host"', mode="client" if router else "peer"))
        self.log_path = tmp / "service.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.log_path, "wb") as logf:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "pi_thimble.cli", "run", "--hardware", "emulated",
                 "--config", str(cfg)], stdout=logf, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, env=env)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def pulses(self) -> list[float]:
        """The pulses at the emulated servo chip [µs] (the status file, ~10 Hz)."""
        for _ in range(100):
            try:
                return json.loads((self.tmp / "status.json").read_text())["pulses_us"]
            except (FileNotFoundError, ValueError, KeyError):
                time.sleep(0.05)
        raise AssertionError(f"no emulator status file:\n{self.log()}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        return int(self.proc.returncode)

    def commands_applied(self) -> int:
        m = re.findall(r"(\d+) commands applied", self.log())
        assert m, self.log()
        return int(m[-1])


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The credentials (read only by the tests): made once for the module."""
    return H.make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture
def device(tmp_path: Path, pki: Any):
    (tmp_path / "svc").mkdir()
    d = Device(tmp_path / "svc", pki.device)
    try:
        yield d
    finally:
        d.stop()


def command_bytes(seq: int, alpha: float, d: float, epoch: int = 0) -> bytes:
    return encode(Command(device_id=DEVICE_ID, seq=seq, t_host=time.monotonic(), alpha=alpha,
                          beta=0.0, d=d, ttl=1.0, mode=CommandMode.POSE, epoch=epoch))


#: [s] for an admitted peer's first State (TLS handshake, declarations, the next period)
CONNECT_S = 15.0


#: the device epoch of the newest State a peer received (the strongest attacker reads the
#: States it is sent and echoes their epoch, as the host does)
_EPOCH: dict[int, int] = {}


def _state_seen(s: Any) -> tuple[Any, threading.Event]:
    """A subscriber on the thimble's States in session ``s`` and the event it sets; the newest
    State's epoch goes to ``_EPOCH[id(s)]``."""
    seen = threading.Event()

    def on_state(smp: Any) -> None:
        msg = decode(bytes(smp.payload.to_bytes()))
        if isinstance(msg, State):
            _EPOCH[id(s)] = msg.epoch
        seen.set()

    sub = s.declare_subscriber(f"{PREFIX}/thimble/{DEVICE_ID}/state", on_state)
    return sub, seen


def attack(conf: Any, seconds: float = 1.0, seq0: int = 1, *, admitted: bool) -> int:
    """A peer that puts well-formed commands (a hard press) at 100 Hz; returns how many.

    ``admitted``: the peer's certificate passes mutual TLS, so only the access-control list
    can refuse its commands; it is first shown to be connected (it receives the thimble's
    States; the device's States go out to every authenticated peer) before it puts. Not
    admitted: TLS refuses it, shown by no State arriving while it puts (so its refusal is
    the handshake's, not a dead path)."""
    import zenoh

    s = zenoh.open(conf)
    n = 0
    try:
        sub, seen = _state_seen(s)
        if admitted:
            assert seen.wait(CONNECT_S), "an admitted peer never received a State"
        key = f"{PREFIX}/thimble/{DEVICE_ID}/cmd"
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            s.put(key, command_bytes(seq0 + n, 0.3, 0.005, _EPOCH.get(id(s), 0)))
            n += 1
            time.sleep(0.01)
        if not admitted:
            assert not seen.is_set(), "a peer TLS should refuse received a State"
        sub.undeclare()
        return n
    finally:
        s.close()


def query_attack(conf: Any, n: int = 30, payload: str = "command") -> dict[str, int]:
    """A peer that sends ``n`` info queries carrying a pressing Command (or, with ``payload =
    "info_request"``, a proper InfoRequest); counts the replies it gets back. The peer is
    first shown to be connected: it receives the thimble's States."""
    import struct

    import zenoh

    s = zenoh.open(conf)
    got = {"info": 0, "error": 0}
    try:
        key = f"{PREFIX}/thimble/{DEVICE_ID}/info"
        sub, seen = _state_seen(s)
        assert seen.wait(CONNECT_S), "the querying peer never received a State"
        sub.undeclare()
        for k in range(n):
            if payload == "command":
                body = command_bytes(5000 + k, 0.3, 0.005, _EPOCH.get(id(s), 0))
            else:  # InfoRequest packed by hand from docs/protocol.md
                body = struct.pack("<2sBBHHHI", b"PT", 2, 3, 8, DEVICE_ID, 0, k + 1)
            for r in s.get(key, payload=body, timeout=0.2):
                got["info" if r.ok is not None else "error"] += 1
        return got
    finally:
        s.close()


def host_info(conf_or_session: Any, timeout: float = 10.0) -> bool:
    """Whether the pt-host identity gets an Info from the thimble's queryable."""
    import zenoh
    from pi_thimble.protocol import Info, decode

    s = zenoh.open(conf_or_session)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for r in s.get(f"{PREFIX}/thimble/{DEVICE_ID}/info", timeout=1.0):
                if r.ok is not None and isinstance(decode(r.ok.payload.to_bytes()), Info):
                    return True
            time.sleep(0.1)
        return False
    finally:
        s.close()


def host_config(pki: Any, endpoint: str, *extra: str) -> Any:
    ap = argparse.ArgumentParser()
    zenoh_config.add_zenoh_arguments(ap)
    return zenoh_config.config_from(
        ap.parse_args(["--tls-dir", str(pki.root), "--connect", endpoint, *extra]), None)


def test_only_the_authorised_host_gets_commands_to_the_servos(device: Device, pki: Any) -> None:
    from pi_thimble.links.zenoh_link import ZenohLink

    states: list[State] = []
    host = ZenohLink(host_config(pki, device.endpoint), prefix=PREFIX, role="host",
                     device_id=DEVICE_ID,
                     on_message=lambda m: states.append(m) if isinstance(m, State) else None)
    try:
        deadline = time.monotonic() + 30.0
        while not states:
            assert device.proc.poll() is None, device.log()
            assert time.monotonic() < deadline, f"no State over mutual TLS:\n{device.log()}"
            time.sleep(0.02)
        rest = device.pulses()
        t_attacks = len(states)

        # ---- every unauthorised peer presses for a second; nothing reaches the chip
        # (name: config, admitted by TLS: then only the ACL refuses its commands)
        attackers = {
            "no certificate": (H.zenoh_peer_config([device.endpoint],
                                                   ca_only=str(pki.host / "ca.pem")), False),
            "another CA": (H.zenoh_peer_config([device.endpoint], pki.files("foreign_host")),
                           False),
            "another CA, trusting ours": (H.zenoh_peer_config([device.endpoint], TlsFiles(
                str(pki.host / "ca.pem"), str(pki.foreign_host / "cert.pem"),
                str(pki.foreign_host / "key.pem"))), False),
            "expired host certificate": (H.zenoh_peer_config([device.endpoint],
                                                             pki.files("expired_host")), False),
            "the thimble's own certificate": (H.zenoh_peer_config([device.endpoint],
                                                                  pki.files("device")), True),
            "another thimble's certificate": (H.zenoh_peer_config(
                [device.endpoint], pki.files("other_device")), True),
        }
        sent = {}
        for i, (what, (conf, admitted)) in enumerate(attackers.items()):
            sent[what] = attack(conf, 1.0, seq0=1000 * (i + 1), admitted=admitted)
            assert sent[what] > 20
            assert device.pulses() == rest, f"{what}: the servos moved"
        time.sleep(0.3)
        assert device.pulses() == rest
        assert not any(s.mode == Mode.ACTIVE or s.d > 0 for s in states[t_attacks:]), \
            "a State showed an applied attacker command"
        assert device.proc.poll() is None

        # ---- the positive control on the attackers' own path: attack() with the host's
        # certificate is applied (so the refusals above were not a dead path)
        n_ctl = len(states)
        n_control = attack(H.zenoh_peer_config([device.endpoint], pki.files("host")), 1.0,
                           seq0=900_000, admitted=True)
        assert any(s.mode == Mode.ACTIVE and s.d > 0 for s in states[n_ctl:]), \
            "attack() with the host's certificate moved nothing"
        _wait_at_rest(device, rest)  # its watchdog took it back: the host's turn from rest

        # ---- the authorised host presses: pulses change at the chip, State ACTIVE
        n_host = 0
        deadline = time.monotonic() + 10.0
        moved = False
        while time.monotonic() < deadline and not moved:
            n_host += 1
            host.send(Command(device_id=DEVICE_ID, seq=n_host, t_host=time.monotonic(),
                              alpha=0.1, beta=0.0, d=0.002, ttl=1.0, mode=CommandMode.POSE,
                              epoch=host.epoch))
            time.sleep(0.01)
            if n_host % 20 == 0:
                moved = device.pulses() != rest and any(s.mode == Mode.ACTIVE for s in states)
        assert moved, f"the authorised host could not command the thimble:\n{device.log()}"
    finally:
        host.close()
    assert device.stop() == 0
    applied = device.commands_applied()
    assert n_control < applied <= n_host + n_control, (applied, n_host, n_control, sent)
    # credentials never appear in the service's log
    text = device.log()
    for marker in H.PEM_MARKERS:
        assert marker not in text
    for frag in H.key_fragments(pki.device / "key.pem", pki.host / "key.pem"):
        assert frag not in text
    assert "WITHOUT AUTHENTICATION" not in text


def test_another_thimbles_certificate_gets_nothing_from_the_info_queryable(
        device: Device, pki: Any, record_property: Any) -> None:
    """A peer with another thimble's (or the thimble's own) certificate sends Commands as
    info-query payloads, and proper InfoRequests: the device's ACL lets no query of theirs in
    (no reply at all), the servos never move; the host's query is answered."""
    from pi_thimble.links.zenoh_link import ZenohLink

    states: list[State] = []
    host = ZenohLink(host_config(pki, device.endpoint), prefix=PREFIX, role="host",
                     device_id=DEVICE_ID,
                     on_message=lambda m: states.append(m) if isinstance(m, State) else None)
    try:
        deadline = time.monotonic() + 30.0
        while not states:
            assert device.proc.poll() is None, device.log()
            assert time.monotonic() < deadline, f"no State over mutual TLS:\n{device.log()}"
            time.sleep(0.02)
        rest = device.pulses()
        n0 = len(states)
        figures = {}
        for who in ("other_device", "device"):
            conf = H.zenoh_peer_config([device.endpoint], pki.files(who))
            figures[f"{who}: commands"] = query_attack(conf, 30, "command")
            figures[f"{who}: info requests"] = query_attack(
                H.zenoh_peer_config([device.endpoint], pki.files(who)), 10, "info_request")
            assert device.pulses() == rest, f"{who}: the servos moved"
        assert host_info(host_config(pki, device.endpoint)), device.log()
        # the positive control on the attackers' own path: query_attack() with the host's
        # certificate gets every Info
        control = query_attack(H.zenoh_peer_config([device.endpoint], pki.files("host")), 5,
                               "info_request")
        assert control == {"info": 5, "error": 0}, control
        time.sleep(0.3)
        later = states[n0:]
        print("info queries with thimble certificates:", figures)
        record_property("mtls_queries", figures)
        assert all(v == {"info": 0, "error": 0} for v in figures.values()), figures
        assert later and not any(s.mode == Mode.ACTIVE or s.d > 0 for s in later)
        # the ACL stopped them before the link: the device counted no query payload
        from pi_thimble.protocol import Reject

        assert later[-1].rejected[Reject.BAD_TYPE] == 0, later[-1]
    finally:
        host.close()
    assert device.stop() == 0
    assert device.commands_applied() == 0


def test_check_warns_loudly_without_authentication_off_loopback(tmp_path: Path) -> None:
    cfg = tmp_path / "open.toml"
    cfg.write_text(f'calibration_path = "{tmp_path / "cal.json"}"\n[[links]]\ntype = "zenoh"\n'
                   'listen = ["tcp/0.0.0.0:7447"]\nsecurity = "none"\n'
                   '[hardware]\nbackend = "emulated"\n')
    r = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "check", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "WARNING" in r.stderr and "WITHOUT AUTHENTICATION on tcp/0.0.0.0:7447" in r.stderr
    # the same config without the explicit flag is refused (exit 2, the field named)
    cfg.write_text(cfg.read_text().replace('security = "none"\n', ""))
    r = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "check", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "links[0].security" in r.stderr, r.stderr


def _wait_at_rest(device: Device, rest: list[float], timeout: float = 10.0) -> None:
    """Until the chip's pulses are the rest pulses again (AssertionError on timeout)."""
    deadline = time.monotonic() + timeout
    while device.pulses() != rest:
        assert time.monotonic() < deadline, f"not back at rest: {device.pulses()} != {rest}"
        time.sleep(0.05)


def _command_until_moved(host: Any, device: Device, rest: list[float], states: list[State],
                         timeout: float = 15.0) -> int:
    """Send commands at ~100 Hz until the chip's pulses move and a State is ACTIVE; returns
    how many were sent (AssertionError on timeout)."""
    n = 0
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        n += 1
        host.send(Command(device_id=DEVICE_ID, seq=n, t_host=time.monotonic(), alpha=0.1,
                          beta=0.0, d=0.002, ttl=1.0, mode=CommandMode.POSE,
                          epoch=host.epoch))
        time.sleep(0.01)
        if n % 20 == 0 and device.pulses() != rest and any(s.mode == Mode.ACTIVE
                                                            for s in states):
            return n
    raise AssertionError(f"the authorised host could not command the thimble:\n{device.log()}")


def test_through_a_router_only_the_host_commands(tmp_path: Path, pki: Any) -> None:
    """Host and thimble both connect to `thimble-host router` (mutual TLS, the router's ACL);
    the thimble accepts commands from pt-host and the router (which forwards only the host's):
    a thimble certificate connected to the router cannot get a command through."""
    from pi_thimble.links.zenoh_link import ZenohLink

    rep = f"tls/127.0.0.1:{H.free_port()}"
    router_log = tmp_path / "router.log"
    with open(router_log, "wb") as f:
        router = subprocess.Popen(
            [sys.executable, "-m", "host.cli.main", "router", "--listen", rep,
             "--tls-dir", str(pki.router)], stdout=f, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL)
    device = None
    host = None
    try:
        deadline = time.monotonic() + 30.0
        while '"router"' not in router_log.read_text():  # it prints its endpoints when up
            assert router.poll() is None, router_log.read_text()
            assert time.monotonic() < deadline, router_log.read_text()
            time.sleep(0.05)
        (tmp_path / "svc").mkdir()
        device = Device(tmp_path / "svc", pki.device, router=rep)
        states: list[State] = []
        host = ZenohLink(host_config(pki, rep, "--mode", "client"), prefix=PREFIX, role="host",
                         device_id=DEVICE_ID,
                         on_message=lambda m: states.append(m) if isinstance(m, State) else None)
        deadline = time.monotonic() + 30.0
        while not states:
            assert device.proc.poll() is None, device.log()
            assert router.poll() is None, router_log.read_text()
            assert time.monotonic() < deadline, f"no State through the router:\n{device.log()}"
            time.sleep(0.02)
        rest = device.pulses()
        n0 = len(states)
        for i, who in enumerate(("other_device", "device")):
            assert attack(H.zenoh_peer_config([rep], pki.files(who)), 1.0,
                          seq0=1000 * (i + 1), admitted=True) > 20
            assert device.pulses() == rest, f"{who} through the router: the servos moved"
        assert not any(s.mode == Mode.ACTIVE for s in states[n0:])
        # info queries through the router: a thimble certificate gets no reply, and its
        # Commands in query payloads never reach the servos; the host's query is answered
        q = {who: query_attack(H.zenoh_peer_config([rep], pki.files(who)), 30, "command")
             for who in ("other_device", "device")}
        q["other_device: info requests"] = query_attack(
            H.zenoh_peer_config([rep], pki.files("other_device")), 10, "info_request")
        print("info queries through the router:", q)
        assert all(v == {"info": 0, "error": 0} for v in q.values()), q
        assert device.pulses() == rest, "a query through the router moved the servos"
        assert not any(s.mode == Mode.ACTIVE for s in states[n0:])
        assert host_info(host_config(pki, rep, "--mode", "client")), router_log.read_text()
        # the positive control on the attackers' path through the router: the host's
        # certificate gets every Info and its commands applied
        control = query_attack(H.zenoh_peer_config([rep], pki.files("host")), 5,
                               "info_request")
        assert control == {"info": 5, "error": 0}, control
        n_ctl = len(states)
        n_control = attack(H.zenoh_peer_config([rep], pki.files("host")), 1.0, seq0=900_000,
                           admitted=True)
        assert any(s.mode == Mode.ACTIVE and s.d > 0 for s in states[n_ctl:]), \
            "attack() with the host's certificate through the router moved nothing"
        _wait_at_rest(device, rest)
        n_host = _command_until_moved(host, device, rest, states)
    finally:
        if host is not None:
            host.close()
        code = device.stop() if device is not None else None
        router.send_signal(signal.SIGTERM)
        try:
            router.wait(10.0)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5.0)
    assert code == 0 and device is not None
    assert n_control < device.commands_applied() <= n_host + n_control
    text = device.log() + router_log.read_text()
    assert not any(m in text for m in H.PEM_MARKERS)
