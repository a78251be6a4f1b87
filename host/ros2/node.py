"""The ROS 2 node process: ``python -m host.ros2.node``, run by a Python that has rclpy.

It reads frames (host.ros2.wire) on its standard input and publishes them as ROS 2 messages
(the topics of host.ros2.topics), and writes what it receives on its subscriptions as frames on
its standard output. The first input frame is ``("config", {...})``: the node's name and its
subscriptions; the node answers ``("ready", {...})``. Its input ending (the host closed it, or
the host died) stops it; ``"nice": n`` in the config lowers its priority first (the session's
tap: the node must not take the cores from the session's loop). It answers
``("stats", {...})`` (messages published per topic, received per subscription) and exits 0.
It ignores SIGINT: the host stops it.

Nothing of the project but host.ros2.wire and host.ros2.topics is imported here (standard
library, rclpy and the message packages, numpy only for the arrays in the frames).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import IO, TYPE_CHECKING, Protocol

from host.ros2.topics import WORLD, joint_names, thimble_frame, thimble_joint_names
from host.ros2.wire import NodeConfig, NodeReady, NodeStats, Subscription, frame, read_frame

if TYPE_CHECKING:
    import numpy as np

    _Vec = Sequence[float] | np.ndarray  #: a vector's numbers (a quaternion's: w, x, y, z)
    _Rows = Sequence[Sequence[float]] | np.ndarray  #: one vector per arm

log = logging.getLogger(__name__)


# The parts of the ROS 2 messages and publishers used here (rclpy and the message packages are
# installed in the ROS 2 venv only, without type hints).
class _Time(Protocol):
    sec: int
    nanosec: int


class _Header(Protocol):
    stamp: _Time
    frame_id: str


class _Stamped(Protocol):
    header: _Header


class _Vector3(Protocol):
    x: float
    y: float
    z: float


class _Quaternion(Protocol):
    w: float
    x: float
    y: float
    z: float


class _Pose(Protocol):
    position: _Vector3
    orientation: _Quaternion


class _PoseStamped(Protocol):
    header: _Header
    pose: _Pose


class _Wrench(Protocol):
    force: _Vector3
    torque: _Vector3


class _WrenchStamped(Protocol):
    header: _Header
    wrench: _Wrench


class _TFMessage(Protocol):
    transforms: list[object]


class _Publisher(Protocol):
    def publish(self, msg: object) -> None: ...

    def get_subscription_count(self) -> int: ...


def _stamp(msg: _Stamped, ns: int) -> None:
    msg.header.stamp.sec = int(ns // 1_000_000_000)
    msg.header.stamp.nanosec = int(ns % 1_000_000_000)


def _ns(stamp: _Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Node:
    """The publishers and subscriptions of one node (module doc)."""

    def __init__(self, cfg: NodeConfig, out: IO[bytes]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import (
            DurabilityPolicy,
            HistoryPolicy,
            QoSProfile,
            ReliabilityPolicy,
            qos_profile_sensor_data,
        )

        self.rclpy = rclpy
        self.out = out
        self.out_lock = threading.Lock()
        rclpy.init(args=None, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(str(cfg.get("node", "thimble_host")),
                                      enable_rosout=False, start_parameter_services=False)
        self.sensor = qos_profile_sensor_data
        self.latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                  reliability=ReliabilityPolicy.RELIABLE,
                                  durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pubs: dict[str, _Publisher] = {}
        self.published: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.modes: dict[str, str] = {}
        self.tf_dt = 1.0 / float(cfg.get("tf_hz", 50.0))
        self._next_tf = -math.inf
        try:
            from tf2_msgs.msg import TFMessage  # not in the PyPI wheels; a ROS install has it
            self.tf_type: Callable[[], _TFMessage] | None = TFMessage
        except ImportError:
            self.tf_type = None
        self.n_robots = int(cfg.get("n_robots", 0))
        self.joint_names = joint_names(self.n_robots)
        for sub in cfg.get("subscribe", []):
            self._subscribe(sub)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self._spin, name="ros2-spin", daemon=True)
        self.spinner.start()

    # ------------------------------------------------------------------ helpers
    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception as exc:  # noqa: BLE001 - the executor shuts down at exit
            log.debug("executor stopped: %s", exc)

    def send(self, call: tuple[object, ...]) -> None:
        data = frame(call)
        with self.out_lock:
            try:
                self.out.write(data)
                self.out.flush()
            except (BrokenPipeError, ValueError, OSError) as exc:  # the host is gone
                log.debug("host gone: %s", exc)

    def pub(self, topic: str, kind: str, latched: bool = False) -> _Publisher:
        p = self.pubs.get(topic)
        if p is None:
            p = self.node.create_publisher(self._type(kind), topic,
                                           self.latched if latched else self.sensor)
            self.pubs[topic] = p
            self.published[topic] = 0
        return p

    def put(self, topic: str, kind: str, msg: object, latched: bool = False) -> None:
        self.pub(topic, kind, latched).publish(msg)
        self.published[topic] += 1

    @staticmethod
    def _type(kind: str) -> type:
        if kind == "JointState":
            from sensor_msgs.msg import JointState
            return JointState
        if kind == "Float64":
            from std_msgs.msg import Float64
            return Float64
        if kind == "String":
            from std_msgs.msg import String
            return String
        from geometry_msgs import msg
        return getattr(msg, kind)

    def _subscribe(self, sub: Subscription) -> None:
        from geometry_msgs.msg import PoseStamped, WrenchStamped

        kind, topic = str(sub["kind"]), str(sub["topic"])
        self.received[topic] = 0
        if kind in ("wrench", "grasp"):
            def on_wrench(m: _WrenchStamped, kind: str = kind, topic: str = topic) -> None:
                t_rx = time.monotonic()
                self.received[topic] += 1
                f, tq = m.wrench.force, m.wrench.torque
                self.send(("wrench_in", kind, t_rx, _ns(m.header.stamp),
                           (f.x, f.y, f.z, tq.x, tq.y, tq.z), m.header.frame_id))
            self.node.create_subscription(WrenchStamped, topic, on_wrench, self.sensor)
        elif kind == "pose":
            key = str(sub["key"])

            def on_pose(m: _PoseStamped, key: str = key, topic: str = topic) -> None:
                t_rx = time.monotonic()
                self.received[topic] += 1
                p, q = m.pose.position, m.pose.orientation
                self.send(("pose_in", key, t_rx, _ns(m.header.stamp), (p.x, p.y, p.z),
                           (q.w, q.x, q.y, q.z), m.header.frame_id))
            self.node.create_subscription(PoseStamped, topic, on_pose, self.sensor)
        else:
            raise ValueError(f"subscription kind {kind!r}: allowed wrench, grasp, pose")

    # ------------------------------------------------------------------ messages
    def _pose(self, ns: int, p: _Vec, q: _Vec, frame_id: str = WORLD) -> _PoseStamped:
        from geometry_msgs.msg import PoseStamped

        m: _PoseStamped = PoseStamped()
        _stamp(m, ns)
        m.header.frame_id = frame_id
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(x) for x in p[:3])
        o = m.pose.orientation
        o.w, o.x, o.y, o.z = (float(x) for x in q[:4])
        return m

    def _wrench(self, ns: int, frame_id: str, f: _Vec, tq: _Vec = (0.0, 0.0, 0.0)
                ) -> _WrenchStamped:
        from geometry_msgs.msg import WrenchStamped

        m: _WrenchStamped = WrenchStamped()
        _stamp(m, ns)
        m.header.frame_id = frame_id
        w = m.wrench
        w.force.x, w.force.y, w.force.z = (float(x) for x in f[:3])
        w.torque.x, w.torque.y, w.torque.z = (float(x) for x in tq[:3])
        return m

    def on_team(self, ns: int, q: _Rows, dq: _Rows, tau: _Rows, p: _Rows, quat: _Rows) -> None:
        from sensor_msgs.msg import JointState

        n = len(q)
        if n != self.n_robots:
            self.n_robots, self.joint_names = n, joint_names(n)
        m = JointState()
        _stamp(m, ns)
        m.name = self.joint_names
        m.position = [float(x) for row in q for x in row]
        m.velocity = [float(x) for row in dq for x in row]
        m.effort = [float(x) for row in tau for x in row]
        self.put("/joint_states", "JointState", m)
        for i in range(n):
            self.put(f"/r{i}/ee_pose", "PoseStamped", self._pose(ns, p[i], quat[i]))
        t = ns * 1e-9
        if self.tf_type is not None and t >= self._next_tf:
            self._next_tf = t + self.tf_dt * 0.999
            self._tf(ns, [(f"r{i}_ee", p[i], quat[i]) for i in range(n)])

    def _tf(self, ns: int, frames: list[tuple[str, _Vec, _Vec]]) -> None:
        from geometry_msgs.msg import TransformStamped

        if self.tf_type is None:
            return
        m = self.tf_type()
        for child, p, q in frames:
            ts = TransformStamped()
            _stamp(ts, ns)
            ts.header.frame_id = WORLD
            ts.child_frame_id = child
            tr = ts.transform.translation
            tr.x, tr.y, tr.z = (float(x) for x in p[:3])
            r = ts.transform.rotation
            r.w, r.x, r.y, r.z = (float(x) for x in q[:4])
            m.transforms.append(ts)
        self.put("/tf", "TFMessage", m)

    def on_wrenches(self, ns: int, h_m: _Rows) -> None:
        for i, h in enumerate(h_m):
            self.put(f"/r{i}/wrench", "WrenchStamped", self._wrench(ns, WORLD, h[:3], h[3:6]))

    def on_object(self, ns: int, p: _Vec, q: _Vec) -> None:
        self.put("/object/pose", "PoseStamped", self._pose(ns, p, q))
        if self.tf_type is not None:
            self._tf(ns, [("object", p, q)])

    def on_sigma(self, ns: int, sigma: float) -> None:
        from std_msgs.msg import Float64

        self.put("/internal_force", "Float64", Float64(data=float(sigma)))

    def on_thimble_state(self, ns: int, name: str, force: float, alpha: float, beta: float,
                         d: float, pulses_us: Sequence[float], mode: str) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        fr = thimble_frame(name)
        self.put(f"/thimble/{name}/force", "WrenchStamped",
                 self._wrench(ns, fr, (0.0, 0.0, force)))
        js = JointState()
        _stamp(js, ns)
        js.name = thimble_joint_names(name)
        js.position = [float(alpha), float(beta), float(d)] + [float(u) * 1e-6
                                                               for u in pulses_us[:3]]
        self.put(f"/thimble/{name}/joint_states", "JointState", js)
        if self.modes.get(name) != mode:
            self.modes[name] = mode
            self.put(f"/thimble/{name}/mode", "String", String(data=str(mode)), latched=True)

    def on_thimble_target(self, ns: int, name: str, alpha: float, beta: float,
                          force: float) -> None:
        v = (math.tan(alpha), math.tan(beta), 1.0)
        k = float(force) / math.sqrt(sum(x * x for x in v))
        self.put(f"/thimble/{name}/force_target", "WrenchStamped",
                 self._wrench(ns, thimble_frame(name), [k * x for x in v]))

    def on_operator(self, ns: int, namespace: str, names: Sequence[str], tips: _Rows,
                    valid: Sequence[bool], hand_p: _Vec | None, hand_q: _Vec | None) -> None:
        ns_ = namespace.rstrip("/")
        for name, tip, ok in zip(names, tips, valid, strict=False):
            if ok and all(math.isfinite(float(x)) for x in tip[:3]):
                self.put(f"{ns_}/{name}/pose", "PoseStamped",
                         self._pose(ns, tip, (1.0, 0.0, 0.0, 0.0)))
        if hand_p is not None and hand_q is not None:
            self.put(f"{ns_}/hand", "PoseStamped", self._pose(ns, hand_p, hand_q))

    def on_wrench_out(self, topic: str, force: _Vec, frame_id: str = WORLD) -> None:
        """Publish a WrenchStamped stamped with the wall clock just before it goes out (the
        latency benchmark's publisher)."""
        m = self._wrench(0, frame_id, force[:3], force[3:6] if len(force) >= 6
                         else (0.0, 0.0, 0.0))
        _stamp(m, time.time_ns())
        self.put(topic, "WrenchStamped", m)

    def handle(self, call: tuple[object, ...]) -> None:
        op, args = call[0], call[1:]
        handlers: Mapping[object, Callable[..., None]] = {
            "team": self.on_team, "wrench": self.on_wrenches, "object": self.on_object,
            "sigma": self.on_sigma, "thimble_state": self.on_thimble_state,
            "thimble_target": self.on_thimble_target,
            "operator": self.on_operator, "wrench_out": self.on_wrench_out}
        handler = handlers.get(op)
        if handler is None:
            raise ValueError(f"frame {op!r}")
        handler(*args)

    def matched(self) -> dict[str, int]:
        return {t: int(p.get_subscription_count()) for t, p in self.pubs.items()}

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.spinner.join(2.0)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def child_main(inp: IO[bytes], out: IO[bytes]) -> int:
    first = read_frame(inp)
    if first is None or first[0] != "config":
        out.write(frame(("error", "the first frame must be ('config', {...})")))
        out.flush()
        return 2
    cfg: NodeConfig = first[1]  # a dict: the host sends NodeProcess's config
    sched = "inherited"
    if int(cfg.get("nice", 0)) > 0:  # a best-effort publisher yields the cores to the session
        os.nice(int(cfg["nice"]))
        sched = f"nice +{int(cfg['nice'])}"
    try:
        node = Node(cfg, out)
    except Exception as exc:  # noqa: BLE001 - reported to the host, which raises it
        out.write(frame(("error", f"the ROS 2 node did not start: {type(exc).__name__}: "
                                  f"{exc}")))
        out.flush()
        return 2
    ready: NodeReady = {"rmw": os.environ.get("RMW_IMPLEMENTATION", ""), "scheduling": sched,
                        "tf": node.tf_type is not None,
                        "domain": os.environ.get("ROS_DOMAIN_ID", "0"),
                        "discovery": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")}
    node.send(("ready", ready))
    errors = 0
    first_error = ""
    try:
        while (call := read_frame(inp)) is not None:
            if call[0] == "stop":
                break
            if call[0] == "matched":
                node.send(("matched", node.matched()))
                continue
            try:
                node.handle(call)
            except Exception as exc:  # noqa: BLE001 - counted and reported at the end
                errors += 1
                first_error = first_error or f"{call[0]}: {type(exc).__name__}: {exc}"
    finally:
        stats: NodeStats = {"published": dict(node.published),
                            "received": dict(node.received), "errors": errors,
                            "first_error": first_error, "matched": node.matched()}
        node.send(("stats", stats))
        node.close()
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever else prints goes to standard error, not into the frames
    sys.exit(child_main(sys.stdin.buffer, _out))
