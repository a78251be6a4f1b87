"""A stand-alone ROS 2 node for the tests (run by the ROS 2 venv's Python, .venv-ros2): it knows
nothing of the project but the topics it is given on the command line.

    probe.py listen SECONDS TOPIC=TYPE ...        until SECONDS pass or its input ends, then
                                                  print one JSON line: per topic the count,
                                                  the type seen, the first and last message
    probe.py wrench TOPIC SECONDS HZ FZ [FX]      publish WrenchStamped (header stamp: the
                                                  wall clock; frame world) for SECONDS, then
                                                  stop; prints the count
    probe.py poses NAMESPACE SECONDS HZ           publish PoseStamped for NAMESPACE/thumb/pose
                                                  and NAMESPACE/index/pose: a hand at
                                                  (0.45, 0, 0.13) m closing 9 → 7 cm and
                                                  moving +x by 2 cm over 5 s, then holding

Types are package/msg/Name. Every subscription is best effort (sensor data QoS), but
``.../mode`` topics (reliable, transient local). Publishers wait up to 10 s for a subscriber.
"""

from __future__ import annotations

import importlib
import json
import math
import sys
import threading
import time

import rclpy
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def msg_type(name: str):
    pkg, _, cls = name.replace("/msg/", "/").partition("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), cls)


def to_dict(m):
    if hasattr(m, "get_fields_and_field_types"):
        return {k: to_dict(getattr(m, k)) for k in m.get_fields_and_field_types()}
    if isinstance(m, (list, tuple)) or type(m).__name__ == "array":
        return [to_dict(x) for x in m]
    if isinstance(m, float) and not math.isfinite(m):
        return None
    return m


def listen(seconds: float, specs: list[str]) -> None:
    node = rclpy.create_node("probe_listener")
    seen: dict[str, dict] = {}
    for spec in specs:
        topic, _, tname = spec.partition("=")
        cls = msg_type(tname)
        seen[topic] = {"count": 0, "type": tname}

        def cb(m, topic=topic):
            s = seen[topic]
            s["count"] += 1
            s["class"] = f"{type(m).__module__}.{type(m).__name__}"
            d = to_dict(m)
            s.setdefault("first", d)
            s["last"] = d
            w = d.get("wrench") if isinstance(d, dict) else None
            if w is not None:
                s["max_force_z"] = max(s.get("max_force_z", -1e9), w["force"]["z"])
            s["t_rx_ns"] = time.time_ns()
        qos = LATCHED if topic.endswith("/mode") else qos_profile_sensor_data
        node.create_subscription(cls, topic, cb, qos)
    print(json.dumps({"ready": True}), flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    end = time.monotonic() + seconds
    while time.monotonic() < end and not done.is_set():
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps(seen), flush=True)
    node.destroy_node()


def wait_matched(pubs, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if all(p.get_subscription_count() > 0 for p in pubs):
            return True
        time.sleep(0.05)
    return False


def wrench(topic: str, seconds: float, hz: float, fz: float, fx: float = 0.0) -> None:
    from geometry_msgs.msg import WrenchStamped

    node = rclpy.create_node("probe_wrench")
    pub = node.create_publisher(WrenchStamped, topic, qos_profile_sensor_data)
    matched = wait_matched([pub])
    print(json.dumps({"ready": True, "matched": matched}), flush=True)
    n = 0
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        m = WrenchStamped()
        now = time.time_ns()
        m.header.stamp.sec, m.header.stamp.nanosec = now // 10**9, now % 10**9
        m.header.frame_id = "world"
        m.wrench.force.z = float(fz)
        m.wrench.force.x = float(fx)
        pub.publish(m)
        n += 1
        nxt += 1.0 / hz
        time.sleep(max(0.0, nxt - time.monotonic()))
    print(json.dumps({"published": n, "stopped_ns": time.time_ns()}), flush=True)
    node.destroy_node()


def poses(namespace: str, seconds: float, hz: float) -> None:
    from geometry_msgs.msg import PoseStamped

    node = rclpy.create_node("probe_poses")
    ns = namespace.rstrip("/")
    pubs = {f: node.create_publisher(PoseStamped, f"{ns}/{f}/pose", qos_profile_sensor_data)
            for f in ("thumb", "index")}
    matched = wait_matched(list(pubs.values()))
    print(json.dumps({"ready": True, "matched": matched}), flush=True)
    n = 0
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        s = min(1.0, t / 5.0)  # the motion takes 5 s, then the hand holds
        half = 0.045 - 0.01 * s
        x = 0.45 + 0.02 * s
        now = time.time_ns()
        for f, y in (("thumb", -half), ("index", half)):
            m = PoseStamped()
            m.header.stamp.sec, m.header.stamp.nanosec = now // 10**9, now % 10**9
            m.header.frame_id = "world"
            m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, 0.13
            m.pose.orientation.w = 1.0
            pubs[f].publish(m)
        n += 1
        time.sleep(1.0 / hz)
    print(json.dumps({"published": n}), flush=True)
    node.destroy_node()


def main(argv: list[str]) -> int:
    rclpy.init()
    try:
        if argv[0] == "listen":
            listen(float(argv[1]), argv[2:])
        elif argv[0] == "wrench":
            wrench(argv[1], float(argv[2]), float(argv[3]), float(argv[4]),
                   float(argv[5]) if len(argv) > 5 else 0.0)
        elif argv[0] == "poses":
            poses(argv[1], float(argv[2]), float(argv[3]))
        else:
            print(f"unknown command {argv[0]!r}", file=sys.stderr)
            return 2
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
