"""A recording as a rosbag2 bag: ``thimble-host export RECORDING --to rosbag2 OUT``.

The bag (format version 9, MCAP storage, CDR serialization, ROS 2 Kilted message definitions
and type hashes; written with the ``rosbags`` library) holds the topics the live ROS 2 bridge
publishes (host.ros2.topics), at the rate they were recorded, plus ``/tf`` as
``tf2_msgs/msg/TFMessage`` from the recording's Foxglove transforms:

| recording | bag topic | type |
|---|---|---|
| /robots/state | /joint_states, /r<i>/ee_pose | JointState, PoseStamped |
| /robots/wrench | /r<i>/wrench | WrenchStamped |
| /sim/object | /object/pose | PoseStamped |
| /subtask/state (σ) | /internal_force | std_msgs/Float64 |
| /thimble/<n>/state | /thimble/<n>/force, /joint_states, /mode | WrenchStamped, JointState, String|
| /thimble/<n>/command (FORCE) | /thimble/<n>/force_target | WrenchStamped |
| /operator | /operator/<finger>/pose, /operator/hand | PoseStamped |
| /tf | /tf | tf2_msgs/TFMessage |

Every message's log time and header stamp is the recording's log time (the session's start
plus t, wall clock), so ``ros2 bag play`` replays the session at its own pace.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, SupportsFloat

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # the export extra: imported at run time only by export_rosbag2
    from rosbags.interfaces import Connection
    from rosbags.rosbag2 import Writer
    from rosbags.typesys.store import MsgType, Typestore

from host.export.common import Recording, staged_output
from host.ros2.topics import joint_names, thimble_frame, thimble_joint_names

__all__ = ["export_rosbag2", "STORE"]

STORE = "ROS2_KILTED"  #: the rosbags type store: the message definitions of ROS 2 Kilted

_Vec = Sequence[float] | np.ndarray  #: a vector's (or quaternion's, w first) numbers


class _Bag:
    """The rosbags writer and its connections, one per topic."""

    def __init__(self, writer: Writer, typestore: Typestore) -> None:
        self.w, self.ts = writer, typestore
        self.T: dict[str, type[MsgType]] = typestore.types
        self.conns: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}

    def put(self, topic: str, msgtype: str, ns: int, msg: MsgType) -> None:
        c = self.conns.get(topic)
        if c is None:
            c = self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
            self.counts[topic] = 0
        self.w.write(c, int(ns), self.ts.serialize_cdr(msg, msgtype))
        self.counts[topic] += 1

    # message builders
    def header(self, ns: int, frame: str) -> MsgType:
        T = self.T
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000),
                                                   nanosec=int(ns % 1_000_000_000)),
            frame_id=frame)

    def pose(self, ns: int, p: _Vec, q: _Vec, frame: str = "world") -> MsgType:
        T = self.T
        return T["geometry_msgs/msg/PoseStamped"](
            header=self.header(ns, frame),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]),
                                                      z=float(p[2])),
                orientation=self.quat(q)))

    def quat(self, q: _Vec) -> MsgType:  # q: w, x, y, z
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]),
                                                      z=float(q[3]), w=float(q[0]))

    def vec(self, v: _Vec) -> MsgType:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]),
                                                   z=float(v[2]))

    def wrench(self, ns: int, frame: str, f: _Vec, tq: _Vec = (0.0, 0.0, 0.0)) -> MsgType:
        T = self.T
        return T["geometry_msgs/msg/WrenchStamped"](
            header=self.header(ns, frame),
            wrench=T["geometry_msgs/msg/Wrench"](force=self.vec(f), torque=self.vec(tq)))

    def joints(self, ns: int, names: list[str], pos: _Vec, vel: _Vec = (),
               eff: _Vec = ()) -> MsgType:
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(ns, ""), name=list(names),
            position=np.asarray(pos, dtype=np.float64).reshape(-1),
            velocity=np.asarray(vel, dtype=np.float64).reshape(-1),
            effort=np.asarray(eff, dtype=np.float64).reshape(-1))


def _num(x: SupportsFloat | str | None) -> float:
    return math.nan if x is None else float(x)


def _arr(x: npt.ArrayLike) -> np.ndarray:
    """Numbers (or rows of numbers) as floats; a None (JSON's NaN) becomes NaN."""
    return np.array(x, dtype=float)


def _team(bag: _Bag, rec: Recording) -> None:
    names: list[str] | None = None
    for t, m in rec.channels.get("/robots/state", []):
        ns = rec.ns(t)
        q, dq, tau = _arr(m["q"]), _arr(m["dq"]), _arr(m["tau"])
        names = names or joint_names(len(q))
        bag.put("/joint_states", "sensor_msgs/msg/JointState", ns,
                bag.joints(ns, names, q, dq, tau))
        for i, (p, qu) in enumerate(zip(m["p"], m["quat"], strict=True)):
            bag.put(f"/r{i}/ee_pose", "geometry_msgs/msg/PoseStamped", ns, bag.pose(ns, p, qu))
    for t, m in rec.channels.get("/robots/wrench", []):
        ns = rec.ns(t)
        for i, h in enumerate(_arr(m["h_m"])):
            bag.put(f"/r{i}/wrench", "geometry_msgs/msg/WrenchStamped", ns,
                    bag.wrench(ns, "world", h[:3], h[3:6]))
    for t, m in rec.channels.get("/sim/object", []):
        ns = rec.ns(t)
        bag.put("/object/pose", "geometry_msgs/msg/PoseStamped", ns,
                bag.pose(ns, m["position"], m["quat"]))
    for t, m in rec.channels.get("/subtask/state", []):
        sigma = _num(m.get("sigma"))
        if math.isfinite(sigma):
            bag.put("/internal_force", "std_msgs/msg/Float64", rec.ns(t),
                    bag.T["std_msgs/msg/Float64"](data=sigma))


def _thimbles(bag: _Bag, rec: Recording) -> None:
    for name in rec.thimbles():
        fr = thimble_frame(name)
        mode = None
        for t, m in rec.channels.get(f"/thimble/{name}/state", []):
            ns = rec.ns(t)
            bag.put(f"/thimble/{name}/force", "geometry_msgs/msg/WrenchStamped", ns,
                    bag.wrench(ns, fr, (0.0, 0.0, _num(m["force"]))))
            pos = [_num(m["alpha"]), _num(m["beta"]), _num(m["d"])] + \
                [_num(u) * 1e-6 for u in m["pulses_us"][:3]]
            bag.put(f"/thimble/{name}/joint_states", "sensor_msgs/msg/JointState", ns,
                    bag.joints(ns, thimble_joint_names(name), pos))
            if m["mode"] != mode:
                mode = m["mode"]
                bag.put(f"/thimble/{name}/mode", "std_msgs/msg/String", ns,
                        bag.T["std_msgs/msg/String"](data=str(mode)))
        for t, m in rec.channels.get(f"/thimble/{name}/command", []):
            if m.get("mode") != "FORCE":
                continue
            ns = rec.ns(t)
            a, b, f = _num(m["alpha"]), _num(m["beta"]), _num(m["force_target"])
            v = np.array([math.tan(a), math.tan(b), 1.0])
            bag.put(f"/thimble/{name}/force_target", "geometry_msgs/msg/WrenchStamped", ns,
                    bag.wrench(ns, fr, f * v / np.linalg.norm(v)))


def _operator(bag: _Bag, rec: Recording) -> None:
    for t, m in rec.channels.get("/operator", []):
        ns = rec.ns(t)
        for name, tip, ok in zip(m["names"], m["fingertips"], m["valid"], strict=True):
            if ok and all(v is not None for v in tip):
                bag.put(f"/operator/{name}/pose", "geometry_msgs/msg/PoseStamped", ns,
                        bag.pose(ns, tip, (1.0, 0.0, 0.0, 0.0)))
        hand = m.get("hand")
        if hand:
            bag.put("/operator/hand", "geometry_msgs/msg/PoseStamped", ns,
                    bag.pose(ns, hand["position"], hand["quat"]))


def _tf(bag: _Bag, rec: Recording) -> None:
    T = bag.T
    for t, m in rec.channels.get("/tf", []):
        ns = rec.ns(t)
        tfs = []
        for tr in m.get("transforms", []):
            s = tr["timestamp"]
            tns = int(s["sec"]) * 1_000_000_000 + int(s["nsec"])
            r, p = tr["rotation"], tr["translation"]
            tfs.append(T["geometry_msgs/msg/TransformStamped"](
                header=bag.header(tns, tr["parent_frame_id"]),
                child_frame_id=tr["child_frame_id"],
                transform=T["geometry_msgs/msg/Transform"](
                    translation=bag.vec((p["x"], p["y"], p["z"])),
                    rotation=bag.quat((r["w"], r["x"], r["y"], r["z"])))))
        bag.put("/tf", "tf2_msgs/msg/TFMessage", ns, T["tf2_msgs/msg/TFMessage"](transforms=tfs))


PARTS: tuple[Callable[[_Bag, Recording], None], ...] = (_team, _thimbles, _operator, _tf)


def export_rosbag2(rec: Recording, out: Path) -> dict[str, Any]:
    """Write the bag folder ``out`` (replaced whole at the end); returns the counts per
    topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer  # the export extra
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(getattr(Stores, STORE))
    with staged_output(out) as tmp:
        w = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        w.open()
        try:
            bag = _Bag(w, ts)
            for part in PARTS:
                part(bag, rec)
        finally:
            w.close()
    return {"format": "rosbag2", "path": str(out), "storage": "mcap", "store": STORE,
            "topics": dict(sorted(bag.counts.items())), "messages": sum(bag.counts.values())}
