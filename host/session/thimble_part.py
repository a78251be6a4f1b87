"""The session's thimble period (100 Hz): read each thimble's State (watchdog: stale → feedback
lost), the backward mapping (31)–(32) of the latest measured wrenches, the rendering (a FORCE
command closed on the FSR, or the open-loop pose mapping) and one command per thimble, kept
alive across short loop stalls.

In (:class:`ThimbleInputs`): the clutch, the control output's h_c^m and h_r^m, the load-free σ,
the operator's fingertips and closing scale. Out (:class:`ThimbleReport`): the FSR forces to
feed back to the operator, and what was read and sent (for the recording). The session's
module doc (``host.session.loop``) describes the whole loop.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pi_thimble.protocol import Command, Mode, State

from host.bridge.client import ThimbleClient
from host.controller.mappings import ThimbleLimits, backward_mapping, thimble_mapping
from host.controller.rendering import force_command, pose_squeeze_limit, squeeze_limit
from host.operators.base import OperatorSample
from host.session.config import SessionConfig
from host.session.events import EventLog
from host.session.keepalive import CommandKeeper
from host.session.steps import pad_offset, thimble_frames

log = logging.getLogger(__name__)

__all__ = ["TrackedThimble", "ThimbleInputs", "StateRead", "CommandSent", "ThimbleReport",
           "ThimblePart"]


@dataclass
class TrackedThimble:
    """What the session knows of one thimble: its client, its fingertip, its watchdog and
    the figures of its summary."""

    name: str
    client: ThimbleClient
    finger: int  # index into the operator's fingertips
    lost: bool = True
    ever: bool = False
    lost_events: int = 0
    lost_time: float = 0.0
    last_force: float = math.nan
    never_warned: bool = False
    force_max: float | None = None  # last renderable maximum it reported [N]
    back_at: float = -math.inf  # session time its feedback last came back [s]
    safe_time: float = 0.0  # time in SAFE (or FAULT) seen by the loop while holding [s]
    felt_err_max: float = 0.0  # worst |felt − asked| while holding [N]
    asked: float = math.nan  # the force the mapping asked last [N]


@dataclass(frozen=True)
class ThimbleInputs:
    """What the thimble period reads from the others."""

    engaged: bool  # the clutch (control)
    h_c_m: np.ndarray | None  # measured external wrench on the object (6,) (None: no output)
    h_r_m: np.ndarray | None  # measured internal wrenches (N − 1, 6)
    sigma_lf: float  # load-free σ at the robots [N] (NaN before the first period)
    tips: np.ndarray | None  # the operator's latest valid fingertips (M, 3) [m]
    closing: float  # the operator's closing scale (below 1: governed)


@dataclass(frozen=True)
class StateRead:
    """One thimble's State as the period read it."""

    thimble: TrackedThimble
    state: State
    age: float | None  # [s] on the host when read
    lost: bool


@dataclass(frozen=True)
class CommandSent:
    """One command the period sent."""

    thimble: TrackedThimble
    command: Command
    f_t: np.ndarray  # ᵗf, the fingertip force it renders (robot scale) [N]  # (3,)
    clipped: bool
    asked: float  # the force the mapping asked [N]


@dataclass(frozen=True)
class ThimbleReport:
    """What one thimble period did."""

    forces: np.ndarray  # FSR force per tracked thimble [N] (NaN: none fresh)  # (K,)
    states: list[StateRead] = field(default_factory=list)
    commands: list[CommandSent] = field(default_factory=list)
    sigma: float = math.nan  # σ of the backward mapping [N] (NaN: nothing rendered)


class ThimblePart:
    """The thimble period of a session over ``items`` ((name, client) pairs)."""

    def __init__(self, items: Sequence[tuple[str, ThimbleClient]], cfg: SessionConfig,
                 n_out: np.ndarray, events: EventLog,
                 keeper: CommandKeeper | None = None) -> None:
        self.items = list(items)
        self.cfg = cfg
        self.n_out = n_out
        self._events = events
        self.keeper = keeper
        self.thimbles: list[TrackedThimble] = []
        self.limits = ThimbleLimits()
        self.sigma = math.nan  # σ of the last backward mapping [N]
        self.forces: dict[str, float] = {}
        self.commands_sent = 0
        self.states_read = 0
        self.saturated_time = 0.0  # rendering clipped or closing governed while holding [s]
        self._saturated_now = False
        self._sat_run = 0
        self._last_tips: np.ndarray | None = None
        self.io_s = 0.0  #: wall time spent reading States and sending commands so far [s]

    # -- set-up
    def query_limits(self) -> ThimbleLimits:
        """The tightest (tilt_max, d_max) the thimbles report in their Info (else defaults)."""
        tilt, dmax = ThimbleLimits().tilt_max, ThimbleLimits().d_max
        for name, client in self.items:
            try:
                info = client.info(0.5)
            except Exception as exc:  # noqa: BLE001 - a missing answer is not fatal
                log.warning("thimble %s: no Info (%s): default limits", name, exc)
                info = None
            if info is not None:
                tilt = min(tilt, float(info.limits.tilt_max))
                dmax = min(dmax, float(info.limits.d_max))
        self.limits = ThimbleLimits(tilt_max=tilt, d_max=dmax)
        return self.limits

    def assign(self, sample: OperatorSample) -> None:
        """Each thimble to the operator's fingertip of its name (else the next free one)."""
        names = list(sample.fingertip_names)
        used: set[int] = set()
        for k, (name, client) in enumerate(self.items):
            idx = names.index(name) if name in names else None
            if idx is None or idx in used:
                idx = next((i for i in range(len(names)) if i not in used), k % len(names))
            used.add(idx)
            self.thimbles.append(TrackedThimble(name, client, idx))

    @property
    def assigned(self) -> bool:
        return bool(self.thimbles)

    def sigma_max(self) -> float:
        """σ_max [N]: the squeeze the thimbles can still render (rendering module doc)."""
        cfg = self.cfg
        if cfg.rendering == "pose":
            return pose_squeeze_limit(self.limits, cfg.s_h, cfg.k_t, cfg.pad_offset_m)
        # the last maximum each thimble reported (kept while its feedback is stale: a stalled
        # link must not lift the limit)
        return squeeze_limit((th.force_max for th in self.thimbles), cfg.s_h)

    # -- the period
    def at_rest(self) -> None:
        """No operator sample yet (the thimbles are not assigned to fingertips): keep the
        devices alive at rest."""
        for name, client in self.items:
            try:
                client.command_pose((0.0, 0.0, 0.0), ttl=self.cfg.thimble_ttl_s)
            except Exception as exc:  # noqa: BLE001 - one bad command must not stop control
                log.warning("thimble %s: rest command not sent: %s", name, exc)

    def tick(self, t: float, inp: ThimbleInputs) -> ThimbleReport:
        cfg = self.cfg
        dt = 1.0 / cfg.thimble_rate_hz
        forces = np.full(len(self.thimbles), math.nan)
        reads = []
        for k, th in enumerate(self.thimbles):
            t0 = time.perf_counter()
            st = th.client.poll()
            age = th.client.age()
            self.io_s += time.perf_counter() - t0
            lost = age is None or age > cfg.thimble_stale_s
            self._watch_feedback(t, th, lost, age, dt)
            if st is not None and not lost:
                forces[k] = float(st.force)
                self._take_state(t, th, st, dt, inp.engaged)
            if st is not None:
                reads.append(StateRead(th, st, age, lost))
        self.forces = {th.name: float(forces[k]) for k, th in enumerate(self.thimbles)}
        sent = self._send_commands(t, inp)
        return ThimbleReport(forces=forces, states=reads, commands=sent, sigma=self.sigma)

    def _watch_feedback(self, t: float, th: TrackedThimble, lost: bool, age: float | None,
                        dt: float) -> None:
        """The thimble's feedback watchdog: lost and back (events, warnings), its lost time."""
        if lost and not th.lost and th.ever:
            th.lost_events += 1
            log.warning("thimble %s (id %d): feedback lost (no state for %.3f s); control "
                        "continues", th.name, th.client.device_id,
                        math.inf if age is None else age)
            self._events(t, "feedback_lost", thimble=th.name)
        elif not lost and th.lost:
            if th.ever:
                log.warning("thimble %s: feedback back", th.name)
                self._events(t, "feedback_back", thimble=th.name)
                th.back_at = t
            th.ever = True
        th.lost = lost
        if lost and not th.ever and not th.never_warned and t >= 1.0:
            th.never_warned = True
            log.warning("thimble %s (id %d): no state received yet; control continues "
                        "without its feedback", th.name, th.client.device_id)
            self._events(t, "feedback_lost", thimble=th.name)
        if lost and th.ever:
            th.lost_time += dt

    def _take_state(self, t: float, th: TrackedThimble, st: State, dt: float,
                    engaged: bool) -> None:
        """A fresh State: the thimble's force, renderable maximum and figures while the team
        holds the object. The maximum is taken when ACTIVE, and not for ``rejoin_hold_s``
        after the feedback came back while an earlier one is known (a restarted device
        re-learns its finger)."""
        th.last_force = float(st.force)
        rejoining = th.force_max is not None and t - th.back_at < self.cfg.rejoin_hold_s
        if int(st.mode) == int(Mode.ACTIVE) and not rejoining:
            th.force_max = float(st.force_max)
        self.states_read += 1
        if not engaged:
            return
        if int(st.mode) in (int(Mode.SAFE), int(Mode.FAULT)):
            th.safe_time += dt
            return
        if math.isfinite(th.asked):
            th.felt_err_max = max(th.felt_err_max, abs(float(st.force) - th.asked))

    def _send_commands(self, t: float, inp: ThimbleInputs) -> list[CommandSent]:
        """Backward mapping (31)–(32) of the measured wrenches → one command per thimble."""
        cfg = self.cfg
        if inp.tips is not None:
            self._last_tips = inp.tips
        tips = self._last_tips
        sent: list[CommandSent] = []
        if not self.thimbles or inp.h_c_m is None or inp.h_r_m is None or tips is None:
            for th in self.thimbles:  # nothing to render yet: keep the devices ACTIVE at rest
                self._send(th, (0.0, 0.0, 0.0), np.zeros(3), sent,
                           force=0.0 if cfg.rendering == "force" else None)
            return sent
        sigma = inp.sigma_lf if math.isfinite(inp.sigma_lf) else None
        bw = backward_mapping(inp.h_c_m, inp.h_r_m, self.n_out, tips, s_h=1.0,
                              include_external=cfg.render_external, sigma=sigma)
        self.sigma = float(bw.sigma)
        R = thimble_frames(tips)  # (M, 3, 3)
        f_t = np.einsum("mji,mj->mi", R, bw.forces)  # ᵗf per fingertip [N, robot scale]
        any_sat = False
        for th in self.thimbles:
            ft = f_t[th.finger]
            sat = (self._render_force(th, ft, sent) if cfg.rendering == "force"
                   else self._render_pose(th, ft, sent))
            any_sat = any_sat or sat
        self._watch_saturation(t, any_sat, inp)
        return sent

    def _render_force(self, th: TrackedThimble, ft: np.ndarray,
                      sent: list[CommandSent]) -> bool:
        """A FORCE command for fingertip force ᵗf ``ft``; True when it was clipped."""
        cfg = self.cfg
        rf = force_command(ft, cfg.s_h, self.limits, th.force_max)
        th.asked = rf.asked_n
        self._send(th, (rf.alpha, rf.beta, 0.0), ft, sent, clipped=rf.saturated,
                   force=rf.target_n, asked=rf.asked_n)
        return rf.saturated and rf.asked_n > 0.0

    def _render_pose(self, th: TrackedThimble, ft: np.ndarray,
                     sent: list[CommandSent]) -> bool:
        """The open-loop pose of the thimble mapping (with the pad contact offset) for ``ft``;
        True when d was clipped high."""
        cfg = self.cfg
        pose = thimble_mapping(ft, cfg.s_h, cfg.k_t, self.limits)
        d = pose.d
        if d > 0:
            d = min(self.limits.d_max,
                    d + pad_offset(float(np.linalg.norm(ft)), cfg.pad_offset_m,
                                   cfg.pad_offset_ramp_n))
        th.asked = cfg.s_h * float(np.linalg.norm(ft)) if ft[2] > 0 else 0.0
        self._send(th, (pose.alpha, pose.beta, d), ft, sent, clipped=pose.clipped,
                   asked=th.asked)
        return "d_high" in pose.reasons

    def _watch_saturation(self, t: float, any_sat: bool, inp: ThimbleInputs) -> None:
        """Time and events of a rendering clipped (``any_sat``) or a closing governed while the
        team holds the object."""
        sat = inp.engaged and (any_sat or inp.closing < 1.0)
        if sat:
            self.saturated_time += 1.0 / self.cfg.thimble_rate_hz
        # events with a little hysteresis (3 ticks on, 10 off): no flapping at the edge
        self._sat_run = self._sat_run + 1 if sat else min(0, self._sat_run) - 1
        if not self._saturated_now and self._sat_run >= 3:
            self._saturated_now = True
            self._events(t, "rendering_saturated", sigma=self.sigma,
                         sigma_max=self.sigma_max())
        elif self._saturated_now and self._sat_run <= -10:
            self._saturated_now = False
            self._events(t, "rendering_within_range", sigma=self.sigma)

    def _send(self, th: TrackedThimble, pose: Sequence[float], f_t: np.ndarray,
              sent: list[CommandSent], clipped: bool = False, force: float | None = None,
              asked: float = math.nan) -> None:
        ttl = self.cfg.thimble_ttl_s
        client = th.client
        send: Callable[[], Command]
        if force is None:
            p3 = (float(pose[0]), float(pose[1]), float(pose[2]))

            def send() -> Command:
                return client.command_pose(p3, ttl=ttl)
        else:
            a, b, f = float(pose[0]), float(pose[1]), float(force)

            def send() -> Command:
                return client.command_force(a, b, f, ttl=ttl)
        t0 = time.perf_counter()
        try:
            keeper = self.keeper
            if keeper is None:
                cmd = send()
            else:
                with keeper.lock:
                    cmd = send()
                    keeper.sent(th.name, send)
        except Exception as exc:  # noqa: BLE001 - one bad command must not stop control
            log.warning("thimble %s: command %s not sent: %s", th.name, pose, exc)
            return
        finally:
            self.io_s += time.perf_counter() - t0
        self.commands_sent += 1
        sent.append(CommandSent(th, cmd, f_t, clipped, asked))

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per thimble: the loop's figures and the client's counts."""
        out: dict[str, dict[str, Any]] = {}
        for x in self.thimbles:
            d: dict[str, Any] = {
                "device_id": x.client.device_id, "feedback_lost_now": x.lost,
                "lost_events": x.lost_events, "lost_time_s": round(x.lost_time, 3),
                "ever_received": x.ever, "last_force_n": x.last_force,
                "force_max_n": x.force_max, "safe_s_loop": round(x.safe_time, 3),
                "felt_force_error_max": x.felt_err_max}
            s = x.client.stats()
            d.update(states_received=s.received, states_lost=s.lost,
                     commands_sent=s.commands_sent)
            out[x.name] = d
        return out
