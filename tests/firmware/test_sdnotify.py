"""sd_notify against real AF_UNIX datagram sockets: the messages, the watchdog rate limit, abstract
addresses; then the real `pi-thimble run --hardware emulated` process feeding a socket the test
binds (READY, WATCHDOG at the expected rate, STOPPING on SIGTERM, no pings while hung)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from pi_thimble import sdnotify
from pi_thimble.sdnotify import Notifier

pytestmark = pytest.mark.timeout(90)


class Receiver:
    """A bound AF_UNIX datagram socket recording (arrival time [s], bytes) on a thread."""

    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data))

    def snapshot(self) -> list[tuple[float, bytes]]:
        with self._lock:
            return list(self.messages)

    def payloads(self) -> list[bytes]:
        return [m for _, m in self.snapshot()]

    def times_of(self, payload: bytes) -> list[float]:
        return [t for t, m in self.snapshot() if m == payload]

    def wait_for(self, pred, timeout: float) -> list[tuple[float, bytes]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hits = [(t, m) for t, m in self.snapshot() if pred(m)]
            if hits:
                return hits
            time.sleep(0.01)
        raise AssertionError(f"no matching notification within {timeout} s: "
                             f"{self.payloads()[-10:]}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@pytest.fixture
def path_receiver(tmp_path: Path) -> Iterator[tuple[str, Receiver]]:
    path = str(tmp_path / "notify.sock")
    r = Receiver(path)
    try:
        yield path, r
    finally:
        r.close()


@pytest.fixture
def abstract_receiver() -> Iterator[tuple[str, Receiver]]:
    name = f"pi-thimble-test-{uuid.uuid4().hex}"
    r = Receiver(b"\0" + name.encode())
    try:
        yield "@" + name, r
    finally:
        r.close()


# ----------------------------------------------------------------------------- the module


def test_addresses_and_watchdog_environment() -> None:
    assert sdnotify.socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert sdnotify.socket_address("@abc") == b"\0abc"
    for bad in ("", "@", "relative/path", "vsock:2:1234"):
        assert sdnotify.socket_address(bad) is None
    assert sdnotify.watchdog_interval({"WATCHDOG_USEC": "2000000"}, 42) == 2.0
    assert sdnotify.watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "42"},
                                      42) == 0.5
    assert sdnotify.watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "43"},
                                      42) is None  # meant for another process
    for bad in ({}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "x"}, {"WATCHDOG_USEC": "-5"}):
        assert sdnotify.watchdog_interval(bad, 42) is None


def test_no_op_outside_systemd() -> None:
    n = Notifier.from_environment({})
    assert not n.enabled
    assert n.ready("x") is False and n.watchdog(0.0) is False and n.stopping() is False
    assert n.sent == 0
    n.close()


def test_messages_are_byte_exact_on_a_path_socket(path_receiver: tuple[str, Receiver]) -> None:
    path, r = path_receiver
    with Notifier.from_environment({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled and n.watchdog_s is None
        assert n.ready("device 1 (thimble) at 100 Hz")
        assert n.status("ACTIVE\nsecond line")
        assert n.watchdog(1.0) is False  # no WATCHDOG_USEC: never pings
        assert n.stopping()
        assert n.notify(errno=5)
    r.wait_for(lambda m: m == b"ERRNO=5", 5.0)
    assert r.payloads() == [
        b"READY=1\nSTATUS=device 1 (thimble) at 100 Hz",
        b"STATUS=ACTIVE second line",
        b"STOPPING=1",
        b"ERRNO=5",
    ]


def test_watchdog_rate_limited_to_half_the_interval(
        abstract_receiver: tuple[str, Receiver]) -> None:
    name, r = abstract_receiver
    env = {"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "250000", "WATCHDOG_PID": str(os.getpid())}
    with Notifier.from_environment(env) as n:
        assert n.watchdog_s == 0.25 and n.ping_interval == 0.125
        # called every 1/64 s (binary-exact times) for 1 s: one ping per 0.125 s
        sent = [t for t in (i / 64 for i in range(65)) if n.watchdog(t)]
        assert not n.watchdog(1.0 + 0.124) and n.watchdog(1.125)
    assert sent == [k * 0.125 for k in range(9)]
    r.wait_for(lambda m: len(r.times_of(b"WATCHDOG=1")) == 10, 5.0)
    assert set(r.payloads()) == {b"WATCHDOG=1"}


def test_unset_removes_the_variables(monkeypatch: pytest.MonkeyPatch,
                                     path_receiver: tuple[str, Receiver]) -> None:
    path, r = path_receiver
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    with Notifier.from_environment(unset=True) as n:
        assert n.enabled and n.watchdog_s == 1.0
        assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
        assert n.watchdog()
    r.wait_for(lambda m: m == b"WATCHDOG=1", 5.0)


def test_a_full_or_missing_socket_never_blocks(tmp_path: Path) -> None:
    gone = str(tmp_path / "nobody.sock")
    with Notifier(gone, 1.0) as n:
        t0 = time.monotonic()
        assert n.ready() is False and n.watchdog(0.0) is False
        assert n.dropped == 2 and time.monotonic() - t0 < 1.0
    # a receiver that never reads: its queue fills, sends fail at once instead of blocking
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "full.sock"))
    try:
        with Notifier(str(tmp_path / "full.sock")) as n:
            t0 = time.monotonic()
            results = [n.status("x" * 1000) for _ in range(2000)]
            assert time.monotonic() - t0 < 5.0
            assert results[0] is True and results[-1] is False and n.dropped > 0
    finally:
        sock.close()


# ----------------------------------------------------------------------------- in the service


def test_a_hung_loop_stops_feeding_the_watchdog(abstract_receiver: tuple[str, Receiver]) -> None:
    """The loop thread is blocked on the service's own lock (as by a bus write that never
    returns while a command is applied): no ping while it is held, pings again after."""
    from pi_thimble import config
    from pi_thimble.cli.run import systemd_hooks
    from pi_thimble.device import DeviceService
    from pi_thimble.hardware import open_emulated

    name, r = abstract_receiver
    cfg = config.loads('[hardware]\nbackend = "emulated"\n')
    hw = open_emulated(cfg)
    notifier = Notifier.from_environment({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "200000"})
    service = DeviceService(cfg, hw)
    systemd_hooks(service, notifier, "test")
    worker = threading.Thread(target=service.run, daemon=True)
    worker.start()
    try:
        r.wait_for(lambda m: m.startswith(b"READY=1"), 10.0)
        r.wait_for(lambda m: len(r.times_of(b"WATCHDOG=1")) >= 3, 10.0)
        with service._lock:  # the loop cannot start a period while this is held
            time.sleep(0.5)  # a ping sent just before is surely received by now
            t_hold = time.monotonic()
            time.sleep(1.0)  # ten ping intervals
            n_held = len([t for t in r.times_of(b"WATCHDOG=1") if t > t_hold])
        t_free = time.monotonic()
        r.wait_for(lambda m: any(t > t_free for t in r.times_of(b"WATCHDOG=1")), 5.0)
        assert n_held == 0  # ten ping intervals without a ping: systemd would restart it
    finally:
        service.request_stop()
        worker.join(10.0)
        hw.close()
        notifier.close()
    payloads = r.payloads()
    assert payloads[0] == b"READY=1\nSTATUS=test"
    assert b"STATUS=ACTIVE" not in payloads  # status lines carry mode, reason and the text
    assert any(m.startswith(b"STATUS=INIT (STARTUP); test") for m in payloads)


def _service_config(tmp_path: Path) -> Path:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "device.toml"
    cfg.write_text(f'calibration_path = "{tmp_path / "cal.json"}"\n'
                   '[[links]]\ntype = "zenoh"\nmode = "peer"\n'
                   f'listen = ["tcp/127.0.0.1:{port}"]\n'
                   '[hardware]\nbackend = "emulated"\n')
    return cfg


def test_pi_thimble_run_notifies_systemd(tmp_path: Path,
                                         path_receiver: tuple[str, Receiver]) -> None:
    """READY=1 once up, WATCHDOG=1 every WATCHDOG_USEC/2 while the loop runs, none while the
    process is stopped (SIGSTOP), again after SIGCONT, STOPPING=1 on SIGTERM, exit 0."""
    path, r = path_receiver
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="400000", PYTHONUNBUFFERED="1")
    log_path = tmp_path / "run.log"
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "pi_thimble.cli", "run", "--hardware",
                                 "emulated", "--config", str(_service_config(tmp_path))],
                                stdout=logf, stderr=subprocess.STDOUT, env=env)
    try:
        (t_ready, ready), = r.wait_for(lambda m: m.startswith(b"READY=1"), 30.0)
        assert ready == b"READY=1\nSTATUS=device 1 (thimble) at 100 Hz, hardware emulated"
        time.sleep(2.0)
        pings = [t for t in r.times_of(b"WATCHDOG=1") if t >= t_ready]
        gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
        # 0.2 s apart: about 10 in 2 s (one per period, 200, without the rate limit); the
        # arrival times carry the receiver's scheduling jitter, so the median gap is checked
        assert 5 <= len(pings) <= 12, pings
        assert 0.15 < sorted(gaps)[len(gaps) // 2] < 0.6, gaps
        # hung: a stopped process sends nothing (systemd's 0.4 s would expire)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.5)  # a ping sent just before is surely received by now
        t_stop = time.monotonic()
        time.sleep(1.2)
        n_stopped = len([t for t in r.times_of(b"WATCHDOG=1") if t > t_stop])
        proc.send_signal(signal.SIGCONT)
        t_cont = time.monotonic()
        r.wait_for(lambda m: any(t > t_cont for t in r.times_of(b"WATCHDOG=1")), 5.0)
        assert n_stopped == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20.0) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait(5.0)
    payloads = r.payloads()
    assert b"STOPPING=1\nSTATUS=stopping: SIGTERM" in payloads
    i_stop = payloads.index(b"STOPPING=1\nSTATUS=stopping: SIGTERM")
    assert payloads.count(b"STOPPING=1\nSTATUS=stopping: SIGTERM") == 1
    assert not any(m.startswith(b"STOPPING") for m in payloads[i_stop + 1:])
    assert "systemd watchdog 0.4 s: fed from the device loop every 0.2 s" in log_path.read_text()
