"""``--operator ros2[:NAMESPACE]``: the operator's hand and fingertips from ROS 2.

A ROS 2 node in its own process (host.ros2.process) subscribes to geometry_msgs/PoseStamped on
``NAMESPACE/<finger>/pose`` for each fingertip the session names (thumb, index, ...) and on
``NAMESPACE/hand`` (optional: the hand frame for the cooperative rotation), best effort
(``ros2 haptic`` publishes exactly these). Positions are taken as world coordinates [m]
whatever the frame_id says (the node has no tf; the frames seen are counted).

Every pose that arrives makes a sample with the newest position of every fingertip; a
fingertip whose last pose is older than ``stale_s`` (0.1 s, the session's operator watchdog)
is untracked (NaN), so the session freezes the reference as for any source. A pose that is
not finite is rejected and counted. Samples are stamped with this host's clock on arrival
(``t = t_rx``), so the publisher's clock does not need to match.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from host.operators.backends import OperatorContext, Ros2Spec
from host.operators.base import HandPose, OperatorSample, OperatorSource
from host.ros2.process import NodeProcess
from host.ros2.wire import Subscription

__all__ = ["Ros2Operator", "open_ros2"]

log = logging.getLogger(__name__)


class Ros2Operator(OperatorSource):
    """Fingertips (and the hand) as PoseStamped on ROS 2 (module doc)."""

    def __init__(self, namespace: str = "/operator",
                 fingertip_names: tuple[str, ...] = ("thumb", "index"), *,
                 stale_s: float = 0.1, domain_id: int | None = None) -> None:
        super().__init__()
        self.namespace = namespace.rstrip("/") or "/operator"
        self.names = tuple(fingertip_names)
        self.stale_s = float(stale_s)
        self.domain_id = domain_id
        self._lock = threading.Lock()
        self._tips: dict[str, tuple[float, np.ndarray]] = {}
        self._hand: tuple[float, np.ndarray, np.ndarray] | None = None
        self._seq = 0
        self.frames: dict[str, int] = {}
        self.node: NodeProcess | None = None

    def describe(self) -> str:
        return f"ROS 2 poses {self.namespace}/{{{','.join(self.names)}}}/pose"

    def _start(self) -> None:
        subs: list[Subscription] = [
            {"kind": "pose", "key": n, "topic": f"{self.namespace}/{n}/pose"} for n in self.names]
        subs.append({"kind": "pose", "key": "__hand__", "topic": f"{self.namespace}/hand"})
        self.node = NodeProcess({"node": "thimble_operator", "subscribe": subs},
                                on_frame=self._on_frame, domain_id=self.domain_id)
        log.info("listening for operator poses on %s", self.describe())

    def _on_frame(self, call: tuple[Any, ...]) -> None:
        if call[0] != "pose_in":
            return
        _, key, _t_rx_node, _stamp, pos, quat, frame_id = call
        t = time.monotonic()
        p = np.asarray(pos, dtype=float)
        q = np.asarray(quat, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            self._count_bad()
            return
        with self._lock:
            self.frames[str(frame_id)] = self.frames.get(str(frame_id), 0) + 1
            if key == "__hand__":
                nq = float(np.linalg.norm(q))
                if not nq > 0:
                    self._count_bad()
                    return
                self._hand = (t, p, q / nq)
                return
            self._tips[str(key)] = (t, p)
            tips = np.full((len(self.names), 3), math.nan)
            valid = np.zeros(len(self.names), bool)
            for i, n in enumerate(self.names):
                got = self._tips.get(n)
                if got is not None and t - got[0] <= self.stale_s:
                    tips[i], valid[i] = got[1], True
            hand = self._hand
            hand_pose = HandPose(hand[1], hand[2]) if hand is not None and \
                t - hand[0] <= self.stale_s else None
            self._seq += 1
            sample = OperatorSample(t=t, fingertips=tips, fingertip_names=self.names,
                                    valid_mask=valid, seq=self._seq, hand_pose=hand_pose,
                                    t_rx=t)
        self._publish(sample)

    def _close(self) -> None:
        if self.node is not None:
            res = self.node.close()
            log.info("ROS 2 operator node: %s", res.get("node", {}).get("received"))
            self.node = None


def open_ros2(spec: Ros2Spec, ctx: OperatorContext) -> Ros2Operator:
    """The ``ros2`` back end (host.operators.backends); ROS_DOMAIN_ID from the environment."""
    return Ros2Operator(spec.namespace, ctx.fingertip_names)
