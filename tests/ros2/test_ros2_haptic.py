"""`thimble-host ros2 haptic`: a grasp force published by a ROS 2 node in its own process
(probe.py) is felt at two emulated thimbles (their FSRs, through the device's force loop), the
fingertips' forces and modes come back on ROS 2, and when the publisher stops the thimbles
land in SAFE. Latency figures go in the report (``thimble-host ros2 bench`` measures them);
the bounds here only keep a wide margin on this shared 2-core machine."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from host.controller.mappings import S_H

pytestmark = pytest.mark.realtime

SIGMA_N = 10.0  # the lab's grasp force [N, robot scale]


def test_published_grasp_force_is_felt_and_stopping_it_lands_in_safe(ros2, capsys):
    dev = subprocess.Popen(
        ros2.host_cmd("ros2", "haptic", "--grasp", "/lab/grasp", "--emulated-thimbles",
                      "--duration", "120", "--json"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ros2.env)
    try:
        assert dev.stderr is not None
        deadline = time.monotonic() + 90
        lines = []
        while time.monotonic() < deadline:  # the thimbles and the node are up
            line = dev.stderr.readline()
            lines.append(line)
            if "rendering grasp /lab/grasp" in line or not line:
                break
        assert "rendering" in lines[-1], "".join(lines)[-3000:]
        listen = ros2.probe("listen", "120",
                            *[f"/thimble/{n}/force=geometry_msgs/msg/WrenchStamped"
                              for n in ("thumb", "index")],
                            *[f"/thimble/{n}/mode=std_msgs/msg/String"
                              for n in ("thumb", "index")],
                            "/thimble/thumb/force_target=geometry_msgs/msg/WrenchStamped",
                            "/thimble/thumb/joint_states=sensor_msgs/msg/JointState",
                            "/operator/thumb/pose=geometry_msgs/msg/PoseStamped")
        listen.ready()
        pub = ros2.probe("wrench", "/lab/grasp", "3", "100", str(SIGMA_N))
        assert pub.ready()["matched"]
        stopped_ns = pub.result(timeout=30)["stopped_ns"]
        time.sleep(1.5)  # the input goes stale (0.15 s), the devices' watchdogs trip (0.1 s)
        seen = listen.result()
        dev.send_signal(signal.SIGINT)
        out, err = dev.communicate(timeout=60)
    finally:
        if dev.poll() is None:
            dev.kill()
            dev.communicate()
    assert dev.returncode == 0, err[-3000:]
    s = json.loads(out)
    asked = S_H * SIGMA_N  # each fingertip is pressed by s_h σ
    lat = s["latency_ms"]
    with capsys.disabled():
        print(f"\nros2 haptic: asked {asked:.3f} N; felt " + ", ".join(
            f"{n} {t['felt_n']:.3f} N" for n, t in s["thimbles"].items())
            + f"; ROS 2 node → commands sent p50 {lat['node_to_sent']['p50']} ms, p99 "
            f"{lat['node_to_sent']['p99']} ms over {lat['samples']} messages")
    assert s["received"]["grasp"] >= 100 and s["rejected"] == 0, s
    for name, t in s["thimbles"].items():
        assert abs(t["target_n"] - asked) < 1e-6, t  # within force_max: not clipped
        # clipped only if the machine starved the stream and a device came back from SAFE
        # still learning its finger (the saturation rule working); measured 0 when not
        assert t["clipped"] <= 0.05 * t["commands"], t
        # the device regulates on its FSR: felt within 25 % of the set point (measured
        # ≈ 2-3 % off on this machine)
        assert abs(t["felt_n"] - asked) < 0.25 * asked, (name, t)
        assert t["mode"] == "SAFE", (name, t)
        assert seen[f"/thimble/{name}/mode"]["last"]["data"] == "SAFE", seen
        # felt on ROS 2 too: the FSR force the fingertips reported while rendering
        assert seen[f"/thimble/{name}/force"]["max_force_z"] > 0.75 * asked, seen
        t_safe = seen[f"/thimble/{name}/mode"]["t_rx_ns"] - stopped_ns
        # stale after 0.15 s + the device watchdog's 0.1 s; 1.5 s of margin on a loaded machine
        assert 0 < t_safe < 1.5e9, (name, t_safe)
    # once at the stop; a loaded machine may also starve the stream for > 0.15 s before it
    # (then the thimbles went SAFE and came back: the rule working)
    assert s["input_lost_events"] >= 1, s
    # every message rendered within a wide margin (figures above; the bench measures)
    assert lat["samples"] >= 100 and lat["node_to_sent"]["p50"] < 200.0, lat
    tgt = seen["/thimble/thumb/force_target"]["last"]["wrench"]["force"]
    assert tgt["z"] == 0.0  # after the stop: nothing asked
    assert seen["/operator/thumb/pose"]["count"] > 0
