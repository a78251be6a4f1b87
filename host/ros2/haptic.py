"""``thimble-host ros2 haptic``: the thimbles as a ROS 2 haptic device, without our simulator.

A lab's robot publishes what its gripper feels on ROS 2; this renders it on the thimbles the
way the session does (host.session.thimble_part): the backward mapping (31)–(32) onto the
operator's fingertips (host.controller.mappings), the thimble frames, and one FORCE command
per thimble within what that thimble reports it can render (``force_max``, clipped and
flagged: host.controller.rendering.force_command). The topics (docs/ros2.md):

- ``--grasp TOPIC`` (geometry_msgs/WrenchStamped): the grasp's squeeze σ = ``force.z`` [N,
  robot scale], rendered as the internal force pressing every fingertip;
- ``--wrench TOPIC`` (geometry_msgs/WrenchStamped): the wrench on the grasped object, world
  axes [N, N m], rendered through G_h⁺ (the external part);
- both scaled by s_h (``--scale``, the session's 4.7/30) onto the fingertips.

Every input frame is rendered at once, on the thread that receives it from the ROS 2 node
(the latency path: ``thimble-host ros2 bench`` measures it), and again at ``rate_hz`` with
the newest input while it is fresh. SAFE: when no input newer than ``stale_s`` (0.15 s) is
left, no command is sent any more and each device's own watchdog takes it to SAFE (its
100 ms): the thimbles never keep rendering a force the robot no longer reports. A message
with a value that is not finite is rejected and counted.

Out, at ``rate_hz``: each thimble's measured force, its set point, its platform and mode, and
the operator's fingertips and hand (an operator source: ``--operator``; by default a hand at
rest), on the topics of host.ros2.topics.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pi_thimble.defaults import COMMAND_TTL_S
from pi_thimble.protocol import Mode, State

from host.bridge.client import ThimbleClient
from host.controller.mappings import S_H, ThimbleLimits, backward_mapping
from host.controller.rendering import force_command
from host.operators.base import HandPose, OperatorSample, OperatorSource, SteppedSource
from host.ros2.env import Ros2Error
from host.ros2.process import NodeClosed, NodeProcess
from host.ros2.wire import Subscription
from host.session.config import SessionConfig
from host.session.steps import thimble_frames

__all__ = ["HapticConfig", "HapticDevice", "rest_hand"]

log = logging.getLogger(__name__)

MAX_LOG = 200_000  #: latency samples kept
REJOIN_HOLD_S = SessionConfig().rejoin_hold_s  #: force_max not taken this long after ACTIVE [s]


@dataclass(frozen=True)
class HapticConfig:
    """What the haptic device subscribes to and how it renders (module doc)."""

    grasp_topic: str | None = None
    wrench_topic: str | None = None
    s_h: float = S_H  # rendered / robot force
    stale_s: float = 0.15  # input older than this: no more commands (SAFE) [s]
    rate_hz: float = 100.0  # feedback publishing and re-rendering [Hz]
    ttl_s: float = COMMAND_TTL_S  # each command's time to live [s]
    operator_namespace: str = "/operator"  # where the operator's poses are published
    node_name: str = "thimble_haptic"

    def __post_init__(self) -> None:
        if not (self.grasp_topic or self.wrench_topic):
            raise Ros2Error("ros2 haptic: give --grasp TOPIC and/or --wrench TOPIC")
        if not (math.isfinite(self.s_h) and 0.0 < self.s_h <= 10.0):
            raise Ros2Error(f"--scale {self.s_h!r}: allowed 0 < s_h <= 10")
        if not (0.02 <= self.stale_s <= 5.0):
            raise Ros2Error(f"--stale {self.stale_s!r} s: allowed 0.02..5 s")


def rest_hand(names: list[str]) -> OperatorSample:
    """A hand at rest where the keyboard operator starts: fingertips 9 cm apart about
    (0.45, 0, 0.13) m along y (at least two fingertips: the mapping needs a grasp)."""
    names = list(names) + [n for n in ("thumb", "index") if n not in names]
    names = names[:max(2, len(names))]
    m = len(names)
    tips = np.array([[0.45, -0.045 + 0.09 * k / (m - 1), 0.13] for k in range(m)])
    return OperatorSample(t=time.monotonic(), fingertips=tips, fingertip_names=tuple(names),
                          valid_mask=np.ones(m, bool),
                          hand_pose=HandPose(np.array([0.45, 0.0, 0.13]),
                                             np.array([1.0, 0.0, 0.0, 0.0])))


@dataclass
class _Thimble:
    name: str
    client: ThimbleClient
    force_max: float | None = None
    last_target: float = 0.0
    last_alpha: float = 0.0
    last_beta: float = 0.0
    commands: int = 0
    clipped: int = 0
    safe_periods: int = 0
    active_periods: int = 0
    felt_err_max: float = 0.0
    mode: str = ""
    #: the FSR forces of the last 50 ACTIVE States while rendering [N] (``felt_n``: median)
    felt: deque[float] = field(default_factory=lambda: deque(maxlen=50))
    active_since: float = -math.inf  # when it last went ACTIVE [s, monotonic]


@dataclass
class _Input:
    values: tuple[float, ...]
    t_rx: float  # the node's receipt [s, monotonic]
    t_in: float  # here [s, monotonic]
    stamp_ns: int


@dataclass
class _Log:
    kind: list[int] = field(default_factory=list)  # 0 grasp, 1 wrench
    stamp_ns: list[int] = field(default_factory=list)
    t_rx: list[float] = field(default_factory=list)
    t_in: list[float] = field(default_factory=list)
    t_sent: list[float] = field(default_factory=list)
    seqs: list[tuple[int, ...]] = field(default_factory=list)


class HapticDevice:
    """The thimbles rendering a ROS 2 wrench or grasp force (module doc)."""

    def __init__(self, clients: Mapping[str, ThimbleClient], cfg: HapticConfig,
                 operator: OperatorSource | None = None, *, domain_id: int | None = None,
                 limits: ThimbleLimits | None = None) -> None:
        self.cfg = cfg
        self.operator = operator
        self.limits = limits or ThimbleLimits()
        self.thimbles = [_Thimble(n, c) for n, c in clients.items()]
        self._lock = threading.Lock()
        self._inputs: dict[str, _Input] = {}
        self.received = {"grasp": 0, "wrench": 0}
        self.rejected = 0
        self.renders = 0
        self.input_lost_events = 0
        self._fresh = False
        self._t0 = time.monotonic()
        self._rest = rest_hand([t.name for t in self.thimbles])
        self.log = _Log()
        subs: list[Subscription] = [{"kind": k, "topic": t} for k, t in (("grasp", cfg.grasp_topic),
                                                     ("wrench", cfg.wrench_topic)) if t]
        self.node = NodeProcess({"node": cfg.node_name, "subscribe": subs},
                                on_frame=self._on_frame, domain_id=domain_id, eager=True)

    # ------------------------------------------------------------------ input
    def _on_frame(self, call: tuple[Any, ...]) -> None:
        if call[0] != "wrench_in":
            return
        _, kind, t_rx, stamp_ns, values, _frame_id = call
        t_in = time.monotonic()
        vals = tuple(float(v) for v in values)
        if not all(math.isfinite(v) for v in vals):
            self.rejected += 1
            return
        with self._lock:
            self.received[kind] += 1
            self._inputs[kind] = _Input(vals, float(t_rx), t_in, int(stamp_ns))
            seqs = self._render(t_in)
            if seqs is not None and len(self.log.t_in) < MAX_LOG:
                lg = self.log
                lg.kind.append(0 if kind == "grasp" else 1)
                lg.stamp_ns.append(int(stamp_ns))
                lg.t_rx.append(float(t_rx))
                lg.t_in.append(t_in)
                lg.t_sent.append(time.monotonic())
                lg.seqs.append(seqs)

    def _fresh_inputs(self, now: float) -> dict[str, _Input]:
        return {k: v for k, v in self._inputs.items() if now - v.t_in <= self.cfg.stale_s}

    def _hand(self) -> OperatorSample:
        op = self.operator
        sample = None
        if op is not None:
            if isinstance(op, SteppedSource):
                sample = op.step(time.monotonic() - self._t0)
            else:
                sample = op.latest()
        if sample is None or not sample.valid or sample.m < 2:
            return self._rest  # no operator, or untracked: the hand at rest
        return sample

    # ------------------------------------------------------------------ rendering
    def _render(self, now: float) -> tuple[int, ...] | None:
        """One FORCE command per thimble from the fresh inputs (lock held); their sequence
        numbers, or None when nothing is fresh (nothing sent: the devices go SAFE)."""
        fresh = self._fresh_inputs(now)
        if not fresh:
            return None
        hand = self._hand()
        tips = np.asarray(hand.fingertips, dtype=float)
        g = fresh.get("grasp")
        w = fresh.get("wrench")
        sigma = g.values[2] if g is not None else 0.0
        h_c = np.asarray(w.values, dtype=float) if w is not None else np.zeros(6)
        bw = backward_mapping(h_c, np.zeros((1, 6)), np.zeros((2, 3)), tips, s_h=1.0,
                              include_external=w is not None, sigma=sigma)
        R = thimble_frames(tips)
        f_t = np.einsum("mji,mj->mi", R, bw.forces)
        names = list(hand.fingertip_names)
        seqs = []
        for k, th in enumerate(self.thimbles):
            idx = names.index(th.name) if th.name in names else min(k, len(names) - 1)
            rf = force_command(f_t[idx], self.cfg.s_h, self.limits, th.force_max)
            try:
                cmd = th.client.command_force(rf.alpha, rf.beta, rf.target_n, ttl=self.cfg.ttl_s)
            except Exception as exc:  # noqa: BLE001 - one thimble's failure must not stop others
                log.warning("thimble %s: command not sent: %s", th.name, exc)
                continue
            th.commands += 1
            th.clipped += int(rf.saturated and rf.asked_n > 0.0)
            th.last_target, th.last_alpha, th.last_beta = rf.target_n, rf.alpha, rf.beta
            seqs.append(int(cmd.seq))
        self.renders += 1
        return tuple(seqs)

    # ------------------------------------------------------------------ the period
    def tick(self) -> None:
        """One period: the thimbles' States (force_max, SAFE time), the newest input
        rendered again while fresh, the feedback published."""
        now = time.monotonic()
        ns = time.time_ns()
        with self._lock:
            fresh = bool(self._fresh_inputs(now))
            if self._fresh and not fresh:
                self.input_lost_events += 1
                log.warning("ROS 2 input stale (no message for %.2f s): no more commands, the "
                            "thimbles go SAFE", self.cfg.stale_s)
            self._fresh = fresh
            for th in self.thimbles:
                st = th.client.poll()
                if st is not None:
                    self._take_state(th, st, fresh)
            self._render(now)
            hand = self._hand()
        send = self.node.send
        for th in self.thimbles:
            st = th.client.state()
            if st is not None:
                send(("thimble_state", ns, th.name, float(st.force), float(st.alpha),
                      float(st.beta), float(st.d), [float(u) for u in st.pulses_us],
                      st.mode.name))
            send(("thimble_target", ns, th.name, th.last_alpha, th.last_beta,
                  th.last_target if fresh else 0.0))
        hp = hand.hand_pose
        send(("operator", ns, self.cfg.operator_namespace, list(hand.fingertip_names),
              np.asarray(hand.fingertips, float), [bool(v) for v in hand.valid_mask],
              None if hp is None else np.asarray(hp.position, float),
              None if hp is None else np.asarray(hp.quat, float)))

    def _take_state(self, th: _Thimble, st: State, fresh: bool) -> None:
        """A State: its mode, its ``force_max`` (as the session takes it: when ACTIVE, and
        not for ``REJOIN_HOLD_S`` after it came back ACTIVE while an earlier one is known: a
        device back from SAFE re-learns the finger and reports less for some 40 ms)."""
        now = time.monotonic()
        if int(st.mode) == int(Mode.ACTIVE) and th.mode != "ACTIVE":
            th.active_since = now
        th.mode = st.mode.name
        if int(st.mode) == int(Mode.ACTIVE):
            if th.force_max is None or now - th.active_since >= REJOIN_HOLD_S:
                th.force_max = float(st.force_max)
            th.active_periods += 1
            if fresh:
                th.felt.append(float(st.force))
                th.felt_err_max = max(th.felt_err_max, abs(float(st.force) - th.last_target))
        elif int(st.mode) in (int(Mode.SAFE), int(Mode.FAULT)):
            th.safe_periods += 1

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Tick at ``rate_hz`` until ``duration_s`` passed or ``stop`` is set."""
        stop = stop or threading.Event()
        dt = 1.0 / self.cfg.rate_hz
        t_end = math.inf if duration_s is None else time.monotonic() + duration_s
        nxt = time.monotonic()
        while not stop.is_set() and time.monotonic() < t_end:
            self.tick()
            nxt += dt
            delay = nxt - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                nxt = time.monotonic()

    # ------------------------------------------------------------------ figures
    def latency_ms(self) -> dict[str, Any]:
        """ROS 2 receipt → here → commands sent, per input [ms]: median, p99, max."""
        lg = self.log
        if not lg.t_in:
            return {"samples": 0}
        rx, tin, sent = (np.asarray(x) for x in (lg.t_rx, lg.t_in, lg.t_sent))

        def fig(a: np.ndarray) -> dict[str, float]:
            a = a * 1e3
            return {"p50": round(float(np.percentile(a, 50)), 3),
                    "p99": round(float(np.percentile(a, 99)), 3),
                    "max": round(float(a.max()), 3)}

        return {"samples": len(tin), "node_to_host": fig(tin - rx),
                "host_to_sent": fig(sent - tin), "node_to_sent": fig(sent - rx)}

    def summary(self) -> dict[str, Any]:
        return {
            "received": dict(self.received), "rejected": self.rejected,
            "renders": self.renders, "input_lost_events": self.input_lost_events,
            "latency_ms": self.latency_ms(),
            "thimbles": {th.name: {"commands": th.commands, "clipped": th.clipped,
                                   "felt_n": float(np.median(th.felt)) if th.felt
                                   else math.nan, "target_n": th.last_target,
                                   "force_max_n": th.force_max, "mode": th.mode,
                                   "safe_periods": th.safe_periods,
                                   "felt_error_max_n": round(th.felt_err_max, 4)}
                         for th in self.thimbles},
            "node": self.node.handover(),
        }

    def close(self) -> NodeClosed:
        return self.node.close()

    def __enter__(self) -> HapticDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
