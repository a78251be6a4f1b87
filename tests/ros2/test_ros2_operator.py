"""`--operator ros2:NAMESPACE`: PoseStamped fingertips published by a ROS 2 node in its own
process (probe.py) drive a real session (`thimble-host run`, MuJoCo team): the recording's
/operator samples are the published poses, and the session commands the closing they make."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from host.operators.backends import Ros2Spec, parse_operator
from host.operators.base import OperatorConfigError
from host.recording.recorder import read_recording

pytestmark = pytest.mark.realtime


def test_spec_checks_the_namespace() -> None:
    assert parse_operator("ros2") == Ros2Spec("/operator")
    assert parse_operator("ros2:/lab/hand") == Ros2Spec("/lab/hand")
    for bad in ("ros2:/lab/1hand", "ros2:/lab//hand", "ros2:/lab/hand/", "ros2:/la-b"):
        with pytest.raises(OperatorConfigError, match="NAMESPACE"):
            parse_operator(bad)


def test_ros2_pose_publisher_drives_a_session(ros2, tmp_path) -> None:
    rec = tmp_path / "ros2op.mcap"
    run = subprocess.Popen(
        ros2.host_cmd("run", "--operator", "ros2:/lab/hand", "--thimbles", "none",
                      # 6 s: the session's clock runs from its start, and the probe's
                      # publisher may match seconds later (with 4 s one run recorded only
                      # 1.2 s of the hand closing, 4.9 mm of the 5 mm asked below)
                      "--duration", "6", "--no-progress", "--no-figures", "--json",
                      "--record", str(rec)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ros2.env)
    try:
        pub = ros2.probe("poses", "/lab/hand", "120", "100")
        assert pub.ready(timeout=60)["matched"]
        out, err = run.communicate(timeout=180)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 0, err[-3000:]
    summary = json.loads(out)
    assert summary["operator"].startswith("ROS 2 poses /lab/hand"), summary["operator"]
    data = read_recording(rec)
    ops = [m for _, m in data["/operator"]]
    assert len(ops) >= 100, len(ops)
    tips = np.array([m["fingertips"] for m in ops if all(m["valid"])], dtype=float)
    assert tips.shape[0] >= 100 and tips.shape[1:] == (2, 3)
    # the published hand: x 0.45 → 0.47 m, thumb and index ±(4.5 → 3.5) cm in y, z 0.13 m
    assert np.all((tips[:, :, 0] >= 0.45 - 1e-9) & (tips[:, :, 0] <= 0.47 + 1e-9))
    assert np.allclose(tips[:, :, 2], 0.13)
    width = tips[:, 1, 1] - tips[:, 0, 1]
    assert np.all((width >= 0.07 - 1e-9) & (width <= 0.09 + 1e-9)), width
    assert width[-1] < width[0] - 0.005, (width[0], width[-1])  # the hand closed
    # the session followed: closing commands (v_r^d ≠ 0) while the hand closed
    cmds = [m for _, m in data["/subtask/command"] if not m["frozen"]]
    assert cmds, "the session stayed frozen"
    v_r = np.array([np.linalg.norm(np.asarray(m["v_r_d"], dtype=float)) for m in cmds])
    assert v_r.max() > 1e-3, v_r.max()
