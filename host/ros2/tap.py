"""``run|demo --ros2``: what the session records, published on ROS 2 by a node in its own
process (docs/ros2.md has the topic table).

:class:`Ros2Tap` wraps the session's recorder (or stands in for none), as the live view and
the scene do: every ``write`` goes on to the recorder, and the channels the ROS 2 topics are
made of are cut down to their numbers and handed to the node process (host.ros2.process):
never waiting for it, dropping and counting what it cannot take. The team's streams (200 Hz in
the recording) go out at ``team_hz`` (100 Hz) of session time; the thimbles' States and
Commands and the operator's samples at their own 100 Hz.

Stamps: the recording's ``time_origin_ns`` (wall clock at session time 0) plus t.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from host.ros2.process import NodeClosed, NodeProcess

__all__ = ["Ros2Tap", "Ros2Options"]

log = logging.getLogger(__name__)


class TapResult(NodeClosed):
    """:meth:`Ros2Tap.close_tap`'s answer: the node's, and the tap's own cost."""

    tap_s: float  #: wall time the tap took of the recording calls [s]
    tap_failures: int  #: writes whose forwarding failed


class Ros2Options:
    """What ``--ros2`` takes: the node's name, ROS_DOMAIN_ID, the team streams' rate."""

    def __init__(self, *, node_name: str = "thimble_session", domain_id: int | None = None,
                 team_hz: float = 100.0, operator_namespace: str = "/operator",
                 nice: int = 10) -> None:
        self.node_name = node_name
        self.domain_id = domain_id
        self.team_hz = float(team_hz)
        self.operator_namespace = operator_namespace
        self.nice = int(nice)  # the node process's niceness above the session's


def _arr(x: npt.ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float)


class Ros2Tap:
    """The session's recorder (or None) with the ROS 2 node fed from every write."""

    def __init__(self, recorder: Any, options: Ros2Options | None = None, *,
                 n_robots: int = 0) -> None:
        self._rec = recorder
        self.options = options or Ros2Options()
        self.origin_ns = int(getattr(recorder, "time_origin_ns", None) or time.time_ns())
        # nice +10: on a busy machine the session's loop gets the cores first, the node
        # publishes what is left (a stream may lag or drop, the session's clock does not)
        self.node = NodeProcess({"node": self.options.node_name, "n_robots": n_robots,
                                 "nice": self.options.nice},
                                domain_id=self.options.domain_id, eager=False)
        self._dt = 1.0 / self.options.team_hz
        self._next = {"team": -math.inf, "wrench": -math.inf, "object": -math.inf,
                      "sigma": -math.inf}
        self.spent_s = 0.0  #: wall time the tap took of the recording calls [s]
        self.failed = 0
        self.result: TapResult | None = None

    def _ns(self, t: float) -> int:
        return self.origin_ns + int(round(t * 1e9))

    def _due(self, key: str, t: float) -> bool:
        if t < self._next[key]:
            return False
        self._next[key] = t + self._dt * 0.999
        return True

    # -- the recorder's interface
    def write(self, channel: str, t: float, message: object) -> None:
        if self._rec is not None:
            self._rec.write(channel, t, message)
        t0 = time.perf_counter()
        try:
            self._forward(channel, t, message)
        except Exception as exc:  # noqa: BLE001 - ROS 2 must never stop the session
            self.failed += 1
            if self.failed == 1:
                log.warning("ROS 2 tap: %s on %s skipped (further ones counted)", exc, channel)
        self.spent_s += time.perf_counter() - t0

    def write_operator(self, sample: Any, t: float | None = None) -> None:
        if self._rec is not None:
            self._rec.write_operator(sample, t)
        t0 = time.perf_counter()
        try:
            self._operator(sample.receipt_time if t is None else t, sample)
        except Exception as exc:  # noqa: BLE001 - as in write
            self.failed += 1
            log.debug("ROS 2 tap: operator sample skipped: %s", exc)
        self.spent_s += time.perf_counter() - t0

    def _operator(self, t: float, sample: Any) -> None:
        hand = getattr(sample, "hand_pose", None)
        self.node.send(("operator", self._ns(t), self.options.operator_namespace,
                        list(sample.fingertip_names), _arr(sample.fingertips),
                        [bool(v) for v in sample.valid_mask],
                        None if hand is None else _arr(hand.position),
                        None if hand is None else _arr(hand.quat)))

    def _forward(self, channel: str, t: float, m: object) -> None:
        if channel == "/operator" and hasattr(m, "fingertip_names"):
            self._operator(t, m)
            return
        if not isinstance(m, dict):
            return
        send = self.node.send
        if channel == "/robots/state":
            if self._due("team", t):
                send(("team", self._ns(t), _arr(m["q"]), _arr(m["dq"]), _arr(m["tau"]),
                      _arr(m["p"]), _arr(m["quat"])))
        elif channel == "/robots/wrench":
            if self._due("wrench", t):
                send(("wrench", self._ns(t), _arr(m["h_m"])))
        elif channel == "/sim/object":
            if self._due("object", t):
                send(("object", self._ns(t), _arr(m["position"]), _arr(m["quat"])))
        elif channel == "/subtask/state":
            if self._due("sigma", t):
                sigma = float(m.get("sigma", math.nan))
                if math.isfinite(sigma):
                    send(("sigma", self._ns(t), sigma))
        elif channel.startswith("/thimble/"):
            name, _, what = channel[len("/thimble/"):].partition("/")
            if what == "state":
                send(("thimble_state", self._ns(t), name, float(m["force"]),
                      float(m["alpha"]), float(m["beta"]), float(m["d"]),
                      [float(x) for x in m["pulses_us"]], str(m["mode"])))
            elif what == "command" and str(m.get("mode")) == "FORCE":
                send(("thimble_target", self._ns(t), name, float(m["alpha"]),
                      float(m["beta"]), float(m["force_target"])))

    def flush(self) -> None:
        """Hand over what the recorder and the node take now, without waiting."""
        t0 = time.perf_counter()
        self.node.flush()
        self.spent_s += time.perf_counter() - t0
        flush = getattr(self._rec, "flush", None)
        if flush is not None:
            flush()

    @property
    def counts(self) -> dict[str, int]:
        return {} if self._rec is None else dict(self._rec.counts)

    def close_tap(self) -> TapResult:
        """Stop the node (idempotent); returns its hand-over figures and stats."""
        if self.result is None:
            self.result = {**self.node.close(), "tap_s": round(self.spent_s, 4),
                           "tap_failures": self.failed}
        return self.result

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or self.__dict__.get("_rec") is None:
            raise AttributeError(name)
        return getattr(self._rec, name)

