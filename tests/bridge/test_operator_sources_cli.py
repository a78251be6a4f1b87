"""Driving a session without motion capture: the keyboard operator and the example publisher
on the documented Zenoh topic (examples/publish_operator.py), each in real processes on
loopback (a free port, multicast scouting off)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pi_thimble.net import free_port as _free_port

from host.operators.keyboard import KeyboardOperator

REPO = Path(__file__).resolve().parents[2]


def test_keyboard_keys_move_the_hand_and_q_ends() -> None:
    op = KeyboardOperator(stream=io.StringIO("wwaRcco?q"), rate_hz=200.0)
    s0 = op.sample()
    with op:
        deadline = time.monotonic() + 5.0
        while not op.done and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
        s1 = op.latest()
    assert op.done and s1 is not None and op.keys_read == 9
    c0, c1 = s0.fingertips.mean(axis=0), s1.fingertips.mean(axis=0)
    assert c1 - c0 == pytest.approx([0.010, 0.005, 0.005], abs=1e-9)
    ap0 = np.linalg.norm(s0.fingertips[1] - s0.fingertips[0])
    ap1 = np.linalg.norm(s1.fingertips[1] - s1.fingertips[0])
    assert ap1 == pytest.approx(ap0 - 0.004, abs=1e-9)  # closed twice, opened once
    assert s1.fingertip_names == ("thumb", "index") and s1.valid


def _run(args: list[str], tmp: Path, stdin: str | None = None, timeout: float = 180):
    p = subprocess.Popen([sys.executable, "-m", "host.cli.main", "run", *args],
                         cwd=tmp, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "HOME": str(tmp)})
    try:
        out, err = p.communicate(stdin, timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    return p.returncode, out, err


def test_run_with_the_keyboard_operator(tmp_path) -> None:
    from host.recording.recorder import read_recording

    rec = tmp_path / "k.mcap"
    rc, out, err = _run(["--operator", "keyboard", "--thimbles", "none", "--no-progress",
                         "--no-figures", "--record", str(rec), "--json"], tmp_path,
                        stdin="wwwwq")
    assert rc == 0, err
    assert json.loads(out)["operator"].startswith("keyboard")
    ops = read_recording(rec)["/operator"]
    centre = np.mean(ops[-1][1]["fingertips"], axis=0)
    assert centre[0] == pytest.approx(0.45 + 0.02, abs=1e-6)


def test_example_publisher_drives_a_zenoh_session(tmp_path) -> None:
    from host.recording.recorder import read_recording

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    pub = subprocess.Popen([sys.executable, str(REPO / "examples" / "publish_operator.py"),
                            "--listen", ep, "--seconds", "120"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        rec = tmp_path / "z.mcap"
        rc, out, err = _run(["--operator", "zenoh", "--thimbles", "none", "--connect", ep,
                             "--duration", "2", "--no-progress", "--no-figures", "--record",
                             str(rec), "--json"], tmp_path)
        assert rc == 0, err
        summary = json.loads(out)
        assert summary.get("operator_connected", True) is not False
        ops = read_recording(rec)["/operator"]
        assert len(ops) >= 20
        assert ops[0][1]["names"] == ["thumb", "index"]
    finally:
        pub.terminate()
        try:
            pub.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            pub.kill()
            pub.communicate()
