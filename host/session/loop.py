"""The teleoperation session: operator → forward mapping → control → backward mapping → thimbles.

One loop, three rates (docs/architecture.md), all derived from the control clock (the team's time
t):

- every control period (1 kHz): observe the team, step the reference integrator with the
  commanded subtask velocities (first-order hold between operator samples), one
  ``TeamController.step``, apply the torques, step the team;
- every operator period (100 Hz): read the operator source, run its watchdog, estimate the
  fingertip velocities (finite differences, Butterworth low-pass: the operator's tremor is
  8–12 Hz), the forward mapping (26)–(30) → v_c^d, v̇_c^d, v_r^d;
- every thimble period (100 Hz): read the thimbles' states (watchdog: stale → feedback lost),
  feed the FSR forces back to the operator, the backward mapping (31)–(32) of the latest
  measured internal wrench, the thimble mapping (α, β, d) and one command per thimble.

Pacing (host.session.pacing): with ``realtime`` the loop sleeps so that t follows the wall
clock; a lag of up to ``jitter_s`` is made up, a longer one is a stall, not made up, and
reported (``stalled_s``, ``longest_stall_s``, ``late_ticks``, ``loop_busy``); without
``realtime`` the loop runs as fast as it can. The objects that exist when the loop starts are
frozen out of the garbage collector's passes until it ends (``gc.freeze``): a full pass over
them stalled the loop for ≈ 50 ms.

Safety (docs/device.md, docs/session.md): operator stale or untracked → the object reference is
frozen (v_c^d = 0, v_r^d = 0: the grasp is kept) until fresh input returns (the velocity estimate
restarts); thimble stale → control continues, the thimble's feedback is marked lost, a warning is
logged and the summary's ``feedback_lost`` says so; the object is never released because a link
went away.

Engagement (a clutch): the cooperative mapping is engaged only while the team holds the
object, i.e. while the mean measured squeeze is above ``engage_force_n`` (released below
``release_force_n``). Before that the hand's motion (the scripted operator's approach) does
not move the object reference; the relative mapping (closing and opening) is always on.

Pure squeeze (not in the paper; ``squeeze_shape_n``): (30) closes the team along J_r n̂, the
pattern that moves every pad radially in free space. Once the pads rest on the object the
pattern's set-point error presses them with J_rᵀ J_r n̂ instead (the Laplacian of the chain of
pairs): radial at the inner pads, but turned towards the neighbour at the two end pads (60° at
N = 6), more than the pad friction holds; the end pads slid around the object, the grasp
estimate drifted while the object sat on its support (3 mm in 3 s at N = 6), and the lift
started from that error. As the squeeze (σ low-passed at 2 Hz) rises to ``squeeze_shape_n``
the closing command is blended into the pure-squeeze pattern Σ_{i≤k} n̂_i that changes the
mean normal force at the same rate (host.controller.grasp.as_pure_squeeze): every pad pressed
along its own normal, the pattern the moment preload (``MomentPreload``) is computed for. For
N = 2 both patterns are the same.

Load compensation (not in the paper; on by default, ``load_compensation``): (20) has no term
for the object's weight, so when the team lifts an unknown object the cooperative impedance
sags until k_c Δp_c carries it (a velocity error of about m g / D_c ≈ 0.025 m/s for the 0.5 kg
box). Real LWRs compensate a configured payload. The session instead feeds the measured
external wrench forward while the clutch is engaged, h_ff = −LP(h_c^m) (first-order low-pass
``load_filter_hz``, faded in over ``load_ramp_s`` once the operator first moves the object —
commanded speed above ``load_arm_speed`` — and out when the clutch releases; armed earlier, the
feedback would lift a squeezed object off its support on its own), by adding M_c⁻¹ h_ff to the
desired acceleration the controller feeds forward as M_c v̇_c^d — so that h_c^cmd gains
exactly h_ff; the reference itself (and the recorded v̇_c^d) is unchanged.

Rendering (host.controller.rendering): with ``rendering = "force"`` (the default) each thimble
is asked for a fingertip force F* = s_h ‖ᵗf‖ (FORCE commands, with the mapping's tilt) and
regulates it on its FSR; F* is clipped to the ``force_max`` the thimble reports in its State
(flagged), and the operator's closing command is scaled down as σ approaches σ_max =
min_j force_max_j / s_h, so the squeeze stays inside what can be rendered. σ itself is the
squeeze alone (mappings.internal_force_load_free: the null-space part of the measured contact
forces, so the object's weight is not rendered as squeeze). With ``rendering = "pose"`` the
paper's open-loop thimble mapping d = s_h k_t ‖ᵗf‖ is sent instead; its pad contact offset:
the platform travels ``pad_offset_m`` before it touches the finger pad, so the session adds
it to d once a force is rendered (ramped in over ``pad_offset_ramp_n`` of rendered internal
force) — the per-finger calibration the paper does with the FSR (Fig. 5 caption).

Thimble commands are kept alive across loop stalls up to ``keepalive_s`` (50 ms, at most twice
the devices' watchdog: a thread re-sends each thimble's last command; host.session.keepalive),
so a short hiccup of the host does not retract the platforms mid-grasp, while a loop that
hangs, or a host that dies, lets them go SAFE within 150 ms. What the devices did is counted
from every State they publish (host.session.ledger, on the link's receive thread), stalls
included: ``device_safe_s`` is the longest time any thimble spent in SAFE or FAULT after it
first went ACTIVE, by the device's own clock.

Hand rotation: when the operator source tracks a hand frame, its angular velocity (finite
differences of the frame's orientation, low-passed like the fingertip velocities) is ω_vo of
(26) and drives the cooperative rotation (29); without a hand frame ω_vo is the fingertips'
least-squares rotation.

The session is composed of parts with explicit inputs and outputs: the operator period
(host.session.operator_part: OperatorInputs → OperatorReport), the control period
(host.session.control_part: SubtaskCommand → ControlSample, over the one control tick of
host.controller.tick), the thimble period (host.session.thimble_part: ThimbleInputs →
ThimbleReport) and the recording (host.session.record, which takes their reports);
:class:`TeleopSession` wires them, paces them and sums them up. The pure per-tick work is in
small functions (host.session.steps). Everything is recorded into one MCAP file
(docs/session.md lists the channels and fields).
"""
from __future__ import annotations

import gc
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from host.bridge.client import ThimbleClient
from host.controller.team_controller import TeamController
from host.operators.base import FeedbackSink, OperatorSource
from host.recording.recorder import MessageSink
from host.session.config import SessionConfig
from host.session.control_part import ControlPart, ControlSample
from host.session.events import EventLog, EventSink
from host.session.keepalive import CommandKeeper
from host.session.latch import GraspLatch
from host.session.ledger import StateLedger
from host.session.operator_part import OperatorInputs, OperatorPart
from host.session.pacing import Pacer
from host.session.record import SessionRecording
from host.session.stages import Stages
from host.session.thimble_part import ThimbleInputs, ThimblePart
from host.team.interface import EvaluatedTeam, RobotTeam

log = logging.getLogger(__name__)

__all__ = ["TeleopSession", "Progress"]


@dataclass
class Progress:
    """What the progress callback is given (a snapshot)."""

    t: float  # session time [s]
    wall: float  # wall time since start [s]
    phase: str
    squeeze_n: float  # mean measured squeeze of the pads [N]
    finger_forces_n: dict[str, float]  # FSR forces by thimble name [N]
    object_z: float  # object height change since the start [m] (nan if unknown)
    engaged: bool
    frozen: bool
    feedback_lost: dict[str, bool]


class TeleopSession:
    """Operator source + robot team + thimble clients, paced, watched and recorded.

    Args:
        team: the robot team (``RobotTeam``; an ``EvaluatedTeam`` adds evaluation channels).
        operator: an operator source (started by the session if not yet started). A source
            with ``step(t)`` (the scripted operator with ``threaded=False``, or a dropout
            wrapper) is stepped on the session clock and watched on it; others are read with
            ``latest()`` and watched on ``time.monotonic()``.
        thimbles: {name: ThimbleClient}; the name matches an operator fingertip name
            ("thumb", "index"), else thimbles are assigned to fingertips in order.
        config: rates, filters, watchdogs.
        recorder: a recorder (``host.recording``; optional).
        progress: called with a :class:`Progress` about ``progress_hz`` times per second.
        events: called with every event (session time [s], kind, details).
    """

    def __init__(self, team: RobotTeam, operator: OperatorSource,
                 thimbles: Mapping[str, ThimbleClient] | None = None,
                 config: SessionConfig | None = None, *, recorder: MessageSink | None = None,
                 progress: Callable[[Progress], None] | None = None,
                 events: EventSink | None = None) -> None:
        self.cfg = config or SessionConfig()
        if abs(team.dt - self.cfg.control_dt) > 1e-12:
            raise ValueError(f"team.dt = {team.dt} s but SessionConfig.control_dt = "
                             f"{self.cfg.control_dt} s; allowed: equal")
        self.team = team
        self.source = operator
        self.items = list((thimbles or {}).items())
        self.n = team.n_robots
        self.controller = TeamController(self.n, self.cfg.gains)
        self.recording = SessionRecording(recorder, team) if recorder is not None else None
        self.progress = progress
        self.events = EventLog(events)
        if self.recording is not None:
            self.events.add_sink(self.recording.event)
        self.summary: dict[str, Any] = {}
        self.t = 0.0  #: session time of the current control period [s] (readable anywhere)
        self._stop = False
        self.keeper: CommandKeeper | None = None
        if self.cfg.realtime and self.cfg.keepalive_s > 0 and self.items:
            self.keeper = CommandKeeper(max_age_s=self.cfg.keepalive_s)
        self.ledgers: dict[str, StateLedger] = {}
        self.stages = Stages()

    def request_stop(self) -> None:
        """Ask the loop to finish after the current tick (thread-safe)."""
        self._stop = True

    # -------------------------------------------------------------- setup
    def setup(self) -> None:
        """Latch the grasp and build the parts (``run`` does this; tests may call it)."""
        cfg = self.cfg
        self.latch = GraspLatch.take(self.team.observe(), self.controller)
        self.control = ControlPart(self.team, self.controller, self.latch, cfg, self.events)
        self.operator = OperatorPart(self.source, cfg, self.latch, self.events)
        self.thimbles = ThimblePart(self.items, cfg, self.latch.n_out, self.events,
                                    self.keeper)
        self.thimbles.query_limits()
        for name, client in self.items:
            ledger = StateLedger(name, sink=None if self.recording is None
                                 else self.recording.device_sink(name))
            ledger.attach(client.link)
            self.ledgers[name] = ledger
        evaluated = self.team if isinstance(self.team, EvaluatedTeam) else None
        self._obj0 = None if evaluated is None else evaluated.object_pose()[0]
        if self.recording is not None:
            self.recording.info(
                latch=self.latch, operator=self.source,
                thimbles={name: int(c.device_id) for name, c in self.items},
                config={k: v for k, v in cfg.__dict__.items() if k != "gains"},
                gains=cfg.gains.__dict__, object_start=self._obj0)

    # -------------------------------------------------------------- the loop
    def run(self) -> dict[str, Any]:
        """Run until the end condition; returns (and keeps in ``summary``) the summary dict."""
        cfg = self.cfg
        self.source.start()
        self.setup()
        div_op = cfg.divider(cfg.operator_rate_hz)
        div_th = cfg.divider(cfg.thimble_rate_hz)
        div_rec = cfg.divider(cfg.record_hz)
        self.pacer = Pacer(div_op * cfg.control_dt, realtime=cfg.realtime,
                           jitter_s=cfg.jitter_s)
        # what exists now (the team, the model, the clients) is kept out of the collector's
        # full passes, which otherwise stall the loop for ≈ 50 ms now and then
        gc.collect()
        gc.freeze()
        self.pacer.start()
        if self.keeper is not None:
            self.keeper.start()
        last_prog = -math.inf
        done_at: float | None = None
        k, t = 0, 0.0
        stages, clock, ctick = self.stages, Stages.clock, self.control.tick_
        try:
            while not self._stop:
                t = self.t = k * cfg.control_dt
                if k % div_op == 0:
                    self._operator_period(t)
                if k % div_th == 0 and self.items:
                    self._thimble_period(t)
                t0, team0 = clock(), ctick.team_s
                c = self.control.tick(t)
                t1 = clock()
                d_team = ctick.team_s - team0
                stages.add("team", d_team)
                stages.add("law", t1 - t0 - d_team)
                if self.recording is not None and k % div_rec == 0:
                    self._record_control(t, c)
                k += 1
                done_at = self._done_at(t, done_at)
                if self._finished(t, done_at):
                    break
                if k % div_op == 0:
                    if self.recording is not None:
                        t0 = clock()
                        self.recording.flush()  # the hand-over to the recorder never waits
                        stages.add("recording", clock() - t0)
                    busy = self.pacer.period_end(t)
                    stages.period_end(busy, div_op)
                    wall = self.pacer.wall()
                    if self.progress is not None and wall - last_prog >= 1.0 / cfg.progress_hz:
                        last_prog = wall
                        self.progress(self._progress(t, wall))
        finally:
            self._finish(t)
        return self.summary

    def _operator_period(self, t: float) -> None:
        op, ctl, th, stages, clock = (self.operator, self.control, self.thimbles, self.stages,
                                      Stages.clock)
        t0 = clock()
        inp = OperatorInputs(engaged=ctl.engaged, sigma_lf=ctl.sigma_lf(),
                             sigma_max=th.sigma_max())
        t1, map0 = clock(), op.mapping_s
        rep = op.tick(t, inp)
        t2 = clock()
        d_map = op.mapping_s - map0
        stages.add("mappings", t1 - t0 + d_map)
        stages.add("operator", t2 - t1 - d_map)
        if rep.sample is not None and not th.assigned and self.items:
            th.assign(rep.sample)
        if rep.freeze:
            ctl.freeze()
        elif rep.resume:
            ctl.resume()
        if rep.command is not None:
            ctl.set_command(rep.command)
        rec = self.recording
        if rec is not None:
            t0, lv0 = clock(), rec.live_view_s()
            if rep.new_sample and rep.sample is not None:
                rec.operator_sample(t, rep.sample)
            if rep.record_command:
                rec.command(t, ctl, op)
            self._recorded(t0, lv0)

    def _thimble_period(self, t: float) -> None:
        th, ctl, op, stages, clock = (self.thimbles, self.control, self.operator, self.stages,
                                      Stages.clock)
        t0, io0 = clock(), th.io_s
        if not th.assigned:
            th.at_rest()
            stages.add("thimble_io", clock() - t0)
            return
        out = ctl.out
        rep = th.tick(t, ThimbleInputs(
            engaged=ctl.engaged, h_c_m=None if out is None else out.h_c_m,
            h_r_m=None if out is None else out.h_r_m, sigma_lf=ctl.sigma_lf(),
            tips=op.tips(), closing=op.closing))
        t1 = clock()
        d_io = th.io_s - io0
        stages.add("thimble_io", d_io)
        stages.add("mappings", t1 - t0 - d_io)
        src = self.source
        if np.any(np.isfinite(rep.forces)) and isinstance(src, FeedbackSink):
            src.feedback(rep.forces, t=t if op.stepped else None)
        stages.add("operator", clock() - t1)
        rec = self.recording
        if rec is not None:
            t0, lv0 = clock(), rec.live_view_s()
            rec.thimbles(t, rep, op.closing)
            self._recorded(t0, lv0)

    def _recorded(self, t0: float, lv0: float) -> None:
        """The recording stage since ``t0``, the live view's share apart."""
        assert self.recording is not None
        d_lv = self.recording.live_view_s() - lv0
        self.stages.add("live_view", d_lv)
        self.stages.add("recording", Stages.clock() - t0 - d_lv)

    def _record_control(self, t: float, c: ControlSample) -> None:
        rec = self.recording
        assert rec is not None
        t0, lv0 = Stages.clock(), rec.live_view_s()
        rec.control(t, c, sigma=self.control.sigma_lf(), closing=self.operator.closing,
                    load_ff=self.control.load_ff, phase=self.operator.phase,
                    normals=self.latch.normals)
        self._recorded(t0, lv0)

    def _done_at(self, t: float, done_at: float | None) -> float | None:
        """When the operator said it was done (None: not yet, or a fixed duration)."""
        if self.cfg.duration_s is not None or done_at is not None:
            return done_at
        src = self.source
        return t if getattr(src, "done", False) or getattr(src, "finished", False) else None

    def _finished(self, t: float, done_at: float | None) -> bool:
        """The end conditions after the tick at ``t``: the duration asked for, whatever its
        length; without one, the operator done and settled, or the hard stop."""
        cfg = self.cfg
        if cfg.duration_s is not None:
            return t >= cfg.duration_s
        if done_at is not None and t - done_at >= cfg.settle_s:
            return True
        if t >= cfg.max_duration_s:
            log.warning("session reached max_duration_s = %g s", cfg.max_duration_s)
            return True
        return False

    def _finish(self, t: float) -> None:
        """Stop the keep-alive; the summary, kept and recorded."""
        gc.unfreeze()
        if self.keeper is not None:
            self.keeper.stop()
        pacer = getattr(self, "pacer", None)
        wall = pacer.wall() if pacer is not None else math.nan
        if not hasattr(self, "control"):  # set-up failed: nothing ran
            return
        self.summary = self._summary(t, wall)
        if self.recording is not None:
            self.recording.summary(t, self.summary)

    def _object_z(self) -> float:
        if self._obj0 is None:
            return math.nan
        assert isinstance(self.team, EvaluatedTeam)
        return float(self.team.object_pose()[0][2] - self._obj0[2])

    def _progress(self, t: float, wall: float) -> Progress:
        return Progress(t=t, wall=wall, phase=self.operator.phase,
                        squeeze_n=self.control.squeeze_mean,
                        finger_forces_n=dict(self.thimbles.forces), object_z=self._object_z(),
                        engaged=self.control.engaged, frozen=self.operator.watch.frozen,
                        feedback_lost={x.name: x.lost for x in self.thimbles.thimbles})

    def _summary(self, t: float, wall: float) -> dict[str, Any]:
        th, op, cfg = self.thimbles, self.operator, self.cfg
        per = th.summary()
        device_safe = 0.0
        for name, ledger in self.ledgers.items():
            f = ledger.figures()
            device_safe = max(device_safe, f.safe_s + f.fault_s)
            per.setdefault(name, {}).update(
                safe_s=round(f.safe_s + f.fault_s, 3), device=f.as_dict())
        out: dict[str, Any] = {
            "t_end_s": round(t, 4), "wall_s": round(wall, 3), "realtime": cfg.realtime,
            "realtime_factor": round(t / wall, 3) if wall > 0 else math.nan,
            **self.pacer.figures(),
            "stages": self.stages.figures(),
            "n_robots": self.n, "operator": self.source.describe(),
            "operator_freezes": op.watch.freezes,
            "operator_frozen_time_s": round(op.watch.frozen_time, 3),
            "feedback_lost": any(x.lost_events > 0 or x.lost for x in th.thimbles)
            or (bool(self.items) and not th.assigned),
            "thimbles": per, "thimble_commands_sent": th.commands_sent,
            "s_d": op.s_d, "engaged_at_end": self.control.engaged,
            "rendering": cfg.rendering,
            "commands_kept_alive": 0 if self.keeper is None else self.keeper.resent,
            "device_safe_s": round(device_safe, 3),
            "device_safe_s_loop": round(max((x.safe_time for x in th.thimbles), default=0.0),
                                        3),
            "rendering_saturated_s": round(th.saturated_time, 3),
            "felt_force_error_max": max((x.felt_err_max for x in th.thimbles), default=0.0),
            "events": self.events.as_list(),
        }
        if self.recording is not None:
            out["recording"] = self.recording.handover()
        if self._obj0 is not None:
            assert isinstance(self.team, EvaluatedTeam)
            p, _ = self.team.object_pose()
            out["object_displacement_m"] = (p - self._obj0).tolist()
            out["torque_clips"] = int(self.team.clip_count)
        return out
