"""`pi-thimble run --device-id` and the State that shows the servos released at exit.

The real service over the emulator, its config naming device 3, started with
``--device-id 9``: its States carry id 9 on `<prefix>/thimble/9/state` (none on 3), it takes
commands for 9. On SIGTERM a host sees SAFE/SHUTDOWN States, then one last State with pulses
0 (the release), and the process exits 0.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pi_thimble.protocol import Command, Mode, ModeReason, State

pytestmark = pytest.mark.timeout(120)

PREFIX = "exitid"


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_device_id_flag_and_the_release_state(tmp_path: Path) -> None:
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    port = _port()
    cfg = tmp_path / "device.toml"
    cfg.write_text(f'calibration_path = "{tmp_path / "cal.json"}"\n[device]\nid = 3\n'
                   f'[[links]]\ntype = "zenoh"\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                   f'prefix = "{PREFIX}"\n[hardware]\nbackend = "emulated"\n')
    log_path = tmp_path / "service.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pi_thimble.cli", "run", "--hardware", "emulated",
             "--config", str(cfg), "--device-id", "9"],
            stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    states: dict[int, list[State]] = {3: [], 9: []}
    lock = threading.Lock()
    links = []
    try:
        for dev in (3, 9):
            def on(msg: object, dev: int = dev) -> None:
                if isinstance(msg, State):
                    with lock:
                        states[dev].append(msg)

            links.append(ZenohLink(make_config(connect=[f"tcp/127.0.0.1:{port}"]),
                                   prefix=PREFIX, role="host", device_id=dev, on_message=on))
        host = links[1]
        deadline = time.monotonic() + 30.0
        while not states[9]:
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.02)
        seq = 0
        deadline = time.monotonic() + 10.0
        while not any(s.mode == Mode.ACTIVE for s in states[9]):
            assert time.monotonic() < deadline, log_path.read_text()
            seq += 1
            host.send(Command(device_id=9, seq=seq, t_host=time.monotonic(), alpha=0.05,
                              beta=0.0, d=0.002, ttl=1.0, epoch=host.epoch))
            time.sleep(0.01)
        with lock:
            n_before = len(states[9])
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(15.0)
        time.sleep(0.3)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        for link in links:
            link.close()
    with lock:
        tail = states[9][n_before:]
        wrong = list(states[3])
    print("exit:", [(s.mode.name, s.reason.name, s.pulses_us) for s in tail[-3:]])
    assert code == 0, log_path.read_text()
    assert not wrong  # nothing under the config's id: the flag wins
    assert all(s.device_id == 9 for s in states[9])
    shutdown = [s for s in tail if s.reason == ModeReason.SHUTDOWN]
    assert shutdown and all(s.mode == Mode.SAFE for s in shutdown)
    last = tail[-1]
    assert last.pulses_us == (0.0, 0.0, 0.0), last  # the servos released, and shown
    assert all(p > 0 for s in tail[:-1] for p in s.pulses_us)  # only the last one


def test_device_id_flag_out_of_range_is_a_config_error(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "run", "--hardware",
                        "emulated", "--device-id", "70000"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--device-id" in r.stderr and "0..65535" in r.stderr, r.stderr
