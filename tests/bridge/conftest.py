"""Fixtures for the bridge tests: loopback Zenoh peers, a pty null modem, a thimble stand-in.

The thimble stand-in is the real protocol over the real link in the device role: a thread
that publishes :class:`State` at a fixed rate and records the commands it receives; its
:class:`Info` answers info requests (the Zenoh link's queryable, or an ``InfoRequest``
message on serial and CAN). It is not the pi-thimble service (that has its own tests).
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest
import zenoh
from pi_thimble.links.base import Link
from pi_thimble.net import free_port
from pi_thimble.protocol import (
    N_REJECT,
    Calibration,
    Command,
    Info,
    InfoRequest,
    Limits,
    Mode,
    ModeReason,
    State,
    StateFlags,
    decode,
    encode,
)
from pi_thimble.zenoh_config import make_config

PREFIX = "rtt-test"


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peers on tcp/127.0.0.1:<free port>, multicast scouting off: (listener, connector)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(make_config(listen=(ep,)))
    try:
        b = zenoh.open(make_config(connect=(ep,)))
        try:
            yield a, b
        finally:
            b.close()
    finally:
        a.close()


class NullModem:
    """Two pty pairs joined back to back by a relay thread: a null-modem cable.

    ``path_a`` and ``path_b`` are the slave ends; bytes written to one come out of the other
    (bytes the far end has no room for are lost, as on a wire, instead of stalling the relay).
    """

    def __init__(self) -> None:
        self._m_a, self._s_a = os.openpty()
        self._m_b, self._s_b = os.openpty()
        for fd in (self._s_a, self._s_b):
            tty.setraw(fd)
        for fd in (self._m_a, self._m_b):
            os.set_blocking(fd, False)  # a full receiver loses bytes, as on a wire
        self.path_a, self.path_b = os.ttyname(self._s_a), os.ttyname(self._s_b)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        peer = {self._m_a: self._m_b, self._m_b: self._m_a}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                    os.write(peer[fd], data)
                except OSError:  # BlockingIOError included: nothing to read / no room
                    continue

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self._m_a, self._s_a, self._m_b, self._s_b):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def null_modem() -> Iterator[NullModem]:
    nm = NullModem()
    try:
        yield nm
    finally:
        nm.close()


def make_info(device_id: int, name: str = "index") -> Info:
    """A plausible Info for a stand-in device."""
    return Info(
        device_id=device_id, name=name, firmware_version="0.1.0-test", protocol_version=1,
        calibration=Calibration(a=0.08, n=1.0, break_force=0.2, r_m=10_000.0, v_supply=3.3),
        limits=Limits(tilt_max=0.52, d_max=0.004, force_cap=8.0, pulse_min_us=1000.0,
                      pulse_max_us=2000.0),
        geometry_hash=0x1234ABCD, rate_hz=100.0, watchdog_s=0.05,
    )


@dataclass
class FakeThimble:
    """A thimble stand-in over a real device-role link (see the module docstring).

    ``make_link(on_message, info_provider)`` opens the link (the link answers InfoRequest
    messages and info queries from ``info_provider``). ``skip`` makes every k-th state
    go unsent (its seq is still used: a loss the host must count); ``paused`` stops states.
    """

    make_link: Callable[..., Link]
    device_id: int
    rate_hz: float = 200.0
    skip: int = 0
    info: Info | None = None
    commands: list[Command] = field(default_factory=list)
    info_requests: int = 0
    paused: bool = False
    sent: int = 0

    def __post_init__(self) -> None:
        self.info = self.info or make_info(self.device_id)
        self._stop = threading.Event()
        self._seq = 0
        self.link = self.make_link(self._on_message, lambda: self.info)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_message(self, msg: object) -> None:
        if isinstance(msg, Command):
            self.commands.append(msg)
        elif isinstance(msg, InfoRequest):  # the link answers it from info_provider
            self.info_requests += 1

    def state(self, seq: int) -> State:
        last = self.commands[-1] if self.commands else None
        return State(
            device_id=self.device_id, seq=seq, t_device=time.monotonic(), force=1.5,
            adc_raw=300, alpha=last.alpha if last else 0.0, beta=last.beta if last else 0.0,
            d=last.d if last else 0.0, pulses_us=(1500.0, 1500.0, 1500.0),
            mode=Mode.ACTIVE if last else Mode.SAFE,
            reason=ModeReason.NONE if last else ModeReason.STARTUP,
            rejected=(0,) * N_REJECT, watchdog_trips=0, overruns=0, flags=StateFlags.CALIBRATED,
        )

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t_next = time.monotonic()
        while not self._stop.is_set():
            t_next += period
            if not self.paused:
                seq = self._seq
                self._seq += 1
                if not (self.skip and seq % self.skip == self.skip - 1):
                    self.link.send(self.state(seq))
                    self.sent += 1
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()


def _wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


@pytest.fixture
def wait_until() -> Callable[..., bool]:
    """``wait_until(pred, timeout [s])``: poll ``pred`` until true; its last value."""
    return _wait_until


@pytest.fixture
def prefix() -> str:
    return PREFIX


@pytest.fixture
def fake_thimble() -> Iterator[Callable[..., FakeThimble]]:
    """A factory of :class:`FakeThimble` stand-ins; each is closed at teardown."""
    made: list[FakeThimble] = []

    def make(make_link: Callable[..., Link], device_id: int, **kw: object) -> FakeThimble:
        dev = FakeThimble(make_link, device_id, **kw)  # type: ignore[arg-type]
        made.append(dev)
        return dev

    try:
        yield make
    finally:
        for dev in made:
            dev.close()


def _bridged_like_native(dev_session: zenoh.Session, host_session: zenoh.Session,
                         device_url: str, make_device_link: Callable[..., Link],
                         kind: str, device_id: int, fake: Callable[..., FakeThimble]) -> None:
    """The shared bridge scenario (serial and CAN): a wired stand-in behind a Bridge on one
    Zenoh peer is found, queried and commanded from another peer like a native thimble."""
    from pi_thimble.links.zenoh_link import ZenohLink

    from host.bridge.bridge import Bridge
    from host.bridge.client import ThimbleClient
    from host.bridge.discovery import ThimbleDirectory

    native_id = device_id + 100
    wired = fake(make_device_link, device_id, rate_hz=100.0, skip=20,
                 info=make_info(device_id, name="thumb"))
    fake(lambda on_msg, info: ZenohLink(dev_session, PREFIX, "device", native_id,
                                        on_message=on_msg, info_provider=info),
         native_id, rate_hz=100.0, skip=20)
    with ThimbleDirectory(host_session, PREFIX) as directory, \
            Bridge(device_url, dev_session, PREFIX, device_id, silence_timeout=0.4) as bridge:
        both = directory.wait_for(
            lambda es: sum(e.alive and e.info is not None and e.received > 50 for e in es) == 2,
            timeout=15.0)
        assert both, directory.entries()
        bridged, native = directory.get(device_id), directory.get(native_id)
        assert bridged is not None and native is not None
        assert (bridged.link, bridged.bridged) == (kind, True)
        assert (native.link, native.bridged) == ("zenoh", False)
        # the same fields are known for both, from the device's own messages
        b, n = bridged.to_dict(), native.to_dict()
        # (services: the bridge declares the duplicate-id owner token, this bare link not)
        for key in ("link", "bridged", "id", "name", "loss_rate", "received", "lost", "age_s",
                    "force_n", "services"):
            b.pop(key), n.pop(key)
        assert b == n, (b, n)
        assert bridged.name == "thumb" and bridged.info is not None
        expected_info = decode(encode(wired.info))  # floats travel as binary32
        assert bridged.info == expected_info
        assert bridged.state is not None and bridged.state.device_id == device_id
        assert 0.0 < bridged.loss_rate < 0.5  # every 20th state never sent: 5 % (+ drops)
        assert bridged.age is not None and bridged.age < 1.0

        # commands and info queries over Zenoh reach the wired side
        with ThimbleClient(ZenohLink(host_session, PREFIX, "host", device_id)) as client:
            assert _wait_until(lambda: client.state() is not None, 5.0)
            sent = []
            for i in range(5):
                sent.append(client.command(0.01 * i, 0.0, 0.001))
                time.sleep(0.01)
            by_seq = {c.seq: c for c in sent}
            # commands travel with congestion control "drop": a loaded machine may lose one
            assert _wait_until(lambda: sum(c.seq in by_seq for c in wired.commands) >= 3, 5.0)
            got = [c for c in wired.commands if c.seq in by_seq]
            assert [c.seq for c in got] == sorted(c.seq for c in got)  # in order
            for c in got:
                assert c.alpha == pytest.approx(by_seq[c.seq].alpha, abs=1e-4)
                assert c.t_host == by_seq[c.seq].t_host and c.ttl == pytest.approx(0.1)
            info = client.info(timeout=3.0)
            assert info == expected_info
        assert bridge.stats().commands_forwarded >= 3

        # a silent device is withdrawn from Zenoh, and comes back when heard again
        wired.paused = True
        assert directory.wait_for(
            lambda es: any(e.device_id == device_id and not e.alive for e in es), 5.0)
        assert not bridge.up
        assert directory.get(device_id).link == kind  # type: ignore[union-attr]  # still bridged
        wired.paused = False
        assert directory.wait_for(
            lambda es: any(e.device_id == device_id and e.alive and e.appearances == 2
                           and e.info is not None for e in es), 10.0)
        assert directory.get(device_id).link == kind  # type: ignore[union-attr]


@pytest.fixture
def bridged_like_native(fake_thimble) -> Callable[..., None]:
    """``bridged_like_native(dev_session, host_session, url, make_device_link, kind, id)``."""
    def run(*args: object) -> None:
        _bridged_like_native(*args, fake=fake_thimble)  # type: ignore[arg-type]
    return run


@pytest.fixture
def endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:<free port>`` endpoint."""
    return f"tcp/127.0.0.1:{free_port()}"


def _stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT) -> int:
    """Signal ``proc``, wait for it, kill it if it lingers; its return code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            return proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
    return proc.returncode


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen]]:
    """Processes a test starts; every one still running is stopped (SIGINT, then kill)."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in procs:
            _stop_process(p)


@pytest.fixture
def stop_process() -> Callable[..., int]:
    return _stop_process


def thimble_host(*args: str) -> list[str]:
    """The argv of ``thimble-host ARGS`` run by this interpreter."""
    return [sys.executable, "-m", "host.cli.main", *args]


@pytest.fixture
def thimble_host_argv() -> Callable[..., list[str]]:
    return thimble_host
