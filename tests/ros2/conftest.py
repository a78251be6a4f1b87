"""Shared fixtures of the ROS 2 tests: the ROS 2 venv's Python (built by `make ros2-env`, which
`make test` runs), a ROS_DOMAIN_ID of its own per test, and the probe node (probe.py) started
and stopped by the test that uses it."""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PROBE = Path(__file__).with_name("probe.py")


def ros_python() -> str:
    py = REPO / ".venv-ros2" / "bin" / "python"
    if not py.is_file():
        pytest.fail(".venv-ros2 is missing: run `make ros2-env` (`make test` does)")
    return str(py)


def _free_domain(seed: int) -> int:
    rnd = random.Random(seed)
    for _ in range(50):
        d = rnd.randint(1, 100)
        if _ports_free(d):
            return d
    pytest.fail("no free ROS_DOMAIN_ID in 1..100")


def _ports_free(domain: int) -> bool:
    """Fast DDS's ports of a domain (7400 + 250 d + {0, 1, 10, 11, ...}) are unbound here."""
    base = 7400 + 250 * domain
    for off in (0, 1, 10, 11, 12, 13):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", base + off))
            except OSError:
                return False
    return True


@pytest.fixture
def domain() -> int:
    """A ROS_DOMAIN_ID no other participant on this machine uses now (1..100)."""
    return _free_domain(os.getpid() ^ id(object()))


def ros_env(domain: int) -> dict[str, str]:
    """The environment of every process of a ROS 2 test: localhost discovery, its domain,
    the project's RMW; the ROS 2 venv's Python for the project's nodes."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "RMW_"))}
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain),
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp", THIMBLE_ROS2_PYTHON=ros_python())
    return env


class Probe:
    """probe.py in its own process (stopped by :meth:`stop`, always)."""

    def __init__(self, domain: int, *args: str) -> None:
        self.proc = subprocess.Popen([ros_python(), str(PROBE), *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=ros_env(domain))

    def ready(self, timeout: float = 30.0) -> dict:
        line = self._line(timeout)
        assert line.get("ready"), line
        return line

    def _line(self, timeout: float) -> dict:
        import selectors

        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            raise AssertionError(f"probe: no output within {timeout} s")
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise AssertionError(f"probe ended ({self.proc.poll()}): {err[-2000:]}")
        return dict(json.loads(line))

    def result(self, timeout: float = 60.0) -> dict:
        """The probe's last line (a listener is told to finish by the end of its input)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        return self._line(timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


class Ros2Graph:
    """One test's ROS 2 graph: its domain, the environment of its processes, its probes."""

    def __init__(self, domain: int) -> None:
        self.domain = domain
        self.env = ros_env(domain)
        self.probes: list[Probe] = []

    def probe(self, *args: str) -> Probe:
        p = Probe(self.domain, *args)
        self.probes.append(p)
        return p

    @staticmethod
    def host_cmd(*args: str) -> list[str]:
        return [sys.executable, "-m", "host.cli.main", *args]


@pytest.fixture
def ros2(domain: int) -> Iterator[Ros2Graph]:
    """The test's ROS 2 graph; every probe it started is stopped after the test."""
    g = Ros2Graph(domain)
    yield g
    for p in g.probes:
        p.stop()


THIMBLES = ["thumb", "index"]


@pytest.fixture(scope="session")
def demo_ros2(tmp_path_factory) -> Iterator[dict]:
    """One `thimble-host demo --ros2 --duration 4` with a ROS 2 subscriber (probe.py) on every
    topic of the session's table but /tf, shared by the tests of the bridge and of the export
    (its recording): what the subscriber saw, the demo's summary, the recording, the run's
    wall-clock span."""
    import time

    from host.ros2.topics import session_topics

    g = Ros2Graph(_free_domain(os.getpid()))
    out = tmp_path_factory.mktemp("demo_ros2") / "demo"
    rows = [r for r in session_topics(2, THIMBLES, THIMBLES) if r.name != "/tf"]
    try:
        probe = g.probe("listen", "240", *[f"{r.name}={r.type}" for r in rows])
        probe.ready()
        t_start = time.time_ns()
        demo = subprocess.Popen(g.host_cmd("demo", "--ros2", "--duration", "4",
                                           "--no-progress", "--json", "--out", str(out)),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**g.env, "HOME": str(out.parent)})
        try:
            stdout, err = demo.communicate(timeout=240)
        finally:
            if demo.poll() is None:
                demo.kill()
                demo.communicate()
        assert demo.returncode == 0, err[-3000:]
        t_end = time.time_ns()
        seen = probe.result()
        yield {"rows": rows, "seen": seen, "summary": json.loads(stdout)["summary"],
               "recording": out / "demo.mcap", "t_start": t_start, "t_end": t_end}
    finally:
        for p in g.probes:
            p.stop()
