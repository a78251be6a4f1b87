"""The hand-over to the ROS 2 node process never blocks its caller: with the node stopped
(SIGSTOP) the frames pile up to the bound, then are dropped and counted, and each send()
returns at once; a frame the node cannot publish is counted, not fatal; a missing Python for
the node is a clear error."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from host.ros2.env import Ros2Error
from host.ros2.process import NodeProcess


def test_a_stopped_node_never_blocks_the_caller(ros2, monkeypatch) -> None:
    for k, v in ros2.env.items():
        monkeypatch.setenv(k, v)
    node = NodeProcess({"node": "stalled"}, max_pending_bytes=256 * 1024, eager=False)
    q = np.zeros((6, 7))
    try:
        os.kill(node.pid, signal.SIGSTOP)
        worst = 0.0
        for k in range(20000):  # ≈ 12 MB of frames: far beyond the pipe and the bound
            t0 = time.perf_counter()
            node.send(("team", k, q, q, q, np.zeros((6, 3)), np.tile([1.0, 0, 0, 0], (6, 1))))
            if k % 10 == 0:
                node.flush()
            worst = max(worst, time.perf_counter() - t0)
        fig = node.handover()
        # a blocking write would hang here for as long as the node is stopped: until the
        # SIGCONT below, i.e. forever. Measured well under 1 ms alone; 97 ms once under `make
        # test`, where this test only gets the CPU the real-time tests leave (conftest.py):
        # 0.5 s still tells any block from that
        assert worst < 0.5, f"worst send/flush {worst * 1e3:.2f} ms"
        assert fig["dropped"].get("team", 0) > 0 and fig["pending_bytes"] <= 256 * 1024, fig
        assert fig["sent"]["team"] + fig["dropped"]["team"] == 20000
    finally:
        os.kill(node.pid, signal.SIGCONT)
        res = node.close()
    assert res["exit_code"] == 0, res
    assert res["node"]["published"]["/joint_states"] == res["sent"]["team"], res


def test_frames_the_node_cannot_publish_are_counted(ros2, monkeypatch) -> None:
    for k, v in ros2.env.items():
        monkeypatch.setenv(k, v)
    node = NodeProcess({"node": "badframes"})
    node.send(("no_such_frame", 1))
    node.send(("team", 0, "not an array"))
    res = node.close()
    assert res["exit_code"] == 0 and res["node"]["errors"] == 2, res
    assert "no_such_frame" in res["node"]["first_error"]


def test_no_python_for_the_node_is_a_clear_error(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("THIMBLE_ROS2_PYTHON", str(tmp_path / "nope" / "python"))
    with pytest.raises(Ros2Error, match="THIMBLE_ROS2_PYTHON"):
        NodeProcess({"node": "x"})
