"""`thimble-host demo --ros2`: a ROS 2 subscriber in its own process (probe.py, the ROS 2 venv)
receives every topic of the session's table (host.ros2.topics) with its documented type and
sane values; discovery on localhost only, a domain of the test's own."""

from __future__ import annotations

import math

import pytest

from host.ros2.topics import thimble_joint_names

pytestmark = pytest.mark.realtime

THIMBLES = ["thumb", "index"]


def test_demo_publishes_every_topic_with_its_type_and_sane_values(demo_ros2) -> None:
    rows, seen, summary = demo_ros2["rows"], demo_ros2["seen"], demo_ros2["summary"]
    t_start, t_end = demo_ros2["t_start"], demo_ros2["t_end"]
    ros = summary["ros2"]
    assert ros["dropped_total"] == 0, ros
    assert ros["exit_code"] == 0 and ros["node"]["errors"] == 0, ros
    missing = [r.name for r in rows if seen[r.name]["count"] == 0]
    assert not missing, f"no message on {missing}; published {ros['node']['published']}"
    for r in rows:  # the documented type, as the subscriber's own class
        pkg, _, name = r.type.partition("/msg/")
        assert seen[r.name]["class"] == f"{pkg}.msg._{_snake(name)}.{name}", seen[r.name]
    # at 100 Hz for 4 s of session, some lost to discovery: most of them arrive
    assert seen["/joint_states"]["count"] >= 100, seen["/joint_states"]["count"]
    js = seen["/joint_states"]["last"]
    assert js["name"] == [f"r{i}_joint{k}" for i in range(2) for k in range(1, 8)]
    assert len(js["position"]) == 14 and all(abs(x) < 2 * math.pi for x in js["position"])
    # stamps: the recording's time base (wall clock at the session's start + session time),
    # within the demo's run
    for key in ("first", "last"):
        stamp = seen["/joint_states"][key]["header"]["stamp"]
        t_ns = stamp["sec"] * 10**9 + stamp["nanosec"]
        assert t_start <= t_ns <= t_end, (t_start, t_ns, t_end)
    for i in range(2):
        pose = seen[f"/r{i}/ee_pose"]["last"]
        assert pose["header"]["frame_id"] == "world"
        q = pose["pose"]["orientation"]
        assert abs(math.sqrt(sum(q[k] ** 2 for k in "wxyz")) - 1.0) < 1e-6
        p = pose["pose"]["position"]
        assert 0.0 < p["z"] < 1.5 and math.hypot(p["x"], p["y"]) < 1.5, p
        assert seen[f"/r{i}/wrench"]["last"]["header"]["frame_id"] == "world"
    obj = seen["/object/pose"]["last"]["pose"]["position"]
    assert 0.0 < obj["z"] < 1.0, obj
    assert 0.0 <= seen["/internal_force"]["last"]["data"] < 50.0
    for name in THIMBLES:
        f = seen[f"/thimble/{name}/force"]["last"]
        assert f["header"]["frame_id"] == f"thimble_{name}"
        assert 0.0 <= f["wrench"]["force"]["z"] < 50.0
        tj = seen[f"/thimble/{name}/joint_states"]["last"]
        assert tj["name"] == thimble_joint_names(name)
        a, b, d, *pulses = tj["position"]
        assert abs(a) < 0.6 and abs(b) < 0.6 and 0.0 <= d <= 0.012, tj
        assert all(0.0005 <= u <= 0.0025 for u in pulses), pulses  # servo pulses [s]
        assert seen[f"/thimble/{name}/mode"]["last"]["data"] == "ACTIVE"
        tgt = seen[f"/thimble/{name}/force_target"]["last"]["wrench"]["force"]
        assert tgt["z"] >= 0.0
        tip = seen[f"/operator/{name}/pose"]["last"]["pose"]["position"]
        assert 0.2 < tip["x"] < 0.8, tip


def _snake(name: str) -> str:
    return "".join("_" + c.lower() if c.isupper() else c for c in name).lstrip("_")
