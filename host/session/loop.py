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

Pacing: with ``realtime`` the loop sleeps so that t follows the wall clock. A lag of up to
``jitter_s`` (one operator period, 10 ms) is jitter: the next periods run without sleeping
until t has caught up. When the machine stalls the loop longer (a busy host), t falls behind
and the session goes on at the wall clock's rate from where it is — it does not run faster
than real time to make up a stall, because the thimbles regulate in wall time and a session
catching up would see their response (and the operator's feedback) slowed by the catch-up
factor. The stalls are reported (``max_lag_s``: the longest lag, ``stalled_s``: the time not
made up, ``late_ticks``: stalls above 50 ms), and ``loop_busy`` says how much of each operator
period the loop worked (p50 / p99 / max [ms], ``duty`` the mean share: above 1 this machine
cannot keep real time); without ``realtime`` the loop runs as fast as it can. The objects that
exist when the loop starts are frozen out of the garbage collector's passes until it ends
(``gc.freeze``): a full pass over them stalled the loop for ≈ 50 ms.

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

Thimble commands are kept alive across loop stalls up to ``keepalive_s`` (a thread re-sends
each thimble's last command; host.session.keepalive), so a busy host does not make the
devices retract mid-grasp; a loop that hangs longer, or a host that dies, still lets them go
SAFE.

Hand rotation: when the operator source tracks a hand frame, its angular velocity (finite
differences of the frame's orientation, low-passed like the fingertip velocities) is ω_vo of
(26) and drives the cooperative rotation (29); without a hand frame ω_vo is the fingertips'
least-squares rotation.

The pure per-tick work is in small functions (host.session.steps, tested in
tests/controller/test_session_units.py); the three ticks are host.session.operator_tick,
host.session.thimble_tick and host.session.control_tick, over the state declared
in host.session.state; :class:`TeleopSession` is the loop around them. Everything
is recorded into one MCAP file (docs/session.md lists the channels and fields).
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from host.controller import quaternion as quat
from host.controller.filters import (
    Butterworth,
    butter_sos,
    first_order_hold,
    load_filter_step,
    ramp_step,
    sos_step,
)
from host.controller.grasp import MomentPreload
from host.controller.team_controller import TeamController
from host.operators.base import OperatorSource, SteppedSource
from host.operators.dropout import OperatorDropout
from host.session.control_tick import ControlTick
from host.session.operator_tick import OperatorTick
from host.session.state import LOGGER, SessionConfig, _mapping
from host.session.steps import (
    OperatorWatch,
    busy_figures,
    engage_update,
    finger_velocities,
    operator_status,
    pace,
    pad_offset,
    squeeze_forces,
    thimble_frames,
)
from host.session.thimble_tick import ThimbleTick
from host.team.interface import EvaluatedTeam, RobotTeam

log = logging.getLogger(LOGGER)

__all__ = [
    "SessionConfig", "TeleopSession", "Butterworth", "butter_sos", "sos_step",
    "finger_velocities", "engage_update", "squeeze_forces", "first_order_hold",
    "thimble_frames", "pad_offset", "OperatorWatch", "operator_status", "OperatorDropout",
    "Progress", "load_filter_step", "ramp_step",
]



# ------------------------------------------------------------------------------ the session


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


class TeleopSession(OperatorTick, ThimbleTick, ControlTick):
    """Operator source + robot team + thimble clients, paced, watched and recorded.

    Args:
        team: the robot team (``RobotTeam``; a ``MujocoTeam`` adds evaluation channels).
        operator: an operator source (started by the session if not yet started). A source
            with ``step(t)`` (the scripted operator with ``threaded=False``, or a dropout
            wrapper) is stepped on the session clock and watched on it; others are read with
            ``latest()`` and watched on ``time.monotonic()``.
        thimbles: {name: ThimbleClient}; the name matches an operator fingertip name
            ("thumb", "index"), else thimbles are assigned to fingertips in order.
        config: rates, filters, watchdogs.
        recorder: a ``host.recording.recorder.Recorder`` (optional).
        progress: called with a :class:`Progress` about ``progress_hz`` times per second.
    """

    def __init__(self, team: RobotTeam, operator: OperatorSource,
                 thimbles: Mapping[str, Any] | None = None, config: SessionConfig | None = None,
                 *, recorder: Any = None, progress: Callable[[Progress], None] | None = None,
                 events: Callable[[float, str, dict], None] | None = None) -> None:
        self.cfg = config or SessionConfig()
        if abs(team.dt - self.cfg.control_dt) > 1e-12:
            raise ValueError(f"team.dt = {team.dt} s but SessionConfig.control_dt = "
                             f"{self.cfg.control_dt} s; allowed: equal")
        self.team = team
        self.operator = operator
        self.recorder = recorder
        self.progress = progress
        self.on_event = events
        self._stepped = isinstance(operator, SteppedSource)
        self._thimble_items = list((thimbles or {}).items())
        n = team.n_robots
        self.n = n
        self.ctl = TeamController(n, self.cfg.gains)
        self.summary: dict[str, Any] = {}
        self.events: list[tuple[float, str, dict]] = []
        self._stop = False

    def request_stop(self) -> None:
        """Ask the loop to finish after the current tick (thread-safe)."""
        self._stop = True


    # -------------------------------------------------------------- setup
    def _setup(self) -> None:
        self._latch_grasp()
        self._reset_state()
        self.thimble_limits = self._query_limits()
        if self.recorder is not None:
            self._record_info()

    def _latch_grasp(self) -> None:
        """The grasp as the team holds it now: the reference, the pads' normals, the preload."""
        cfg = self.cfg
        obs = self.team.observe()
        self._obs = obs
        ref = self.ctl.latch(obs)
        self.integ = self.ctl.integrator(ref)
        R = quat.to_matrix(obs.quat)  # (N, 3, 3)
        self.normals = R[:, :, 2].copy()  # inward normals n̂_i at latch (tool z)  # (N, 3)
        # N >= 3: the squeeze's pad moments cancelled on q_r^d (host.controller.grasp)
        self._preload = MomentPreload(obs.quat, self.normals, cfg.gains.kappa_r)
        self.p_latch = np.array(obs.p, dtype=float)  # (N, 3)
        self.r_o = float(np.mean(np.linalg.norm(obs.p - obs.p.mean(axis=0), axis=1)))
        self.n_out = _mapping().normals(self.p_latch, self.p_latch.mean(axis=0))  # outward

    def _reset_state(self) -> None:
        """Every tick's state at its start (host.session.state lists them)."""
        cfg = self.cfg
        obs = self._obs
        self._sigma = math.nan
        self.s_d = cfg.s_d
        self.watch = OperatorWatch()
        self.engaged = False
        self.prev_sample = None
        fs = cfg.operator_rate_hz
        self._lp_c = None
        self._lp_r = None
        self._fs = fs
        self.v_c_cmd = np.zeros(6)
        self.a_c_cmd = np.zeros(6)
        self.v_r_cmd = np.zeros((self.n - 1, 6))
        self.t_cmd = 0.0
        self._v_c_f_prev = None
        self._out = None
        self.thimbles = []
        self._fb_forces = {}
        self._t0_obs = obs.t
        self._evaluated = isinstance(self.team, EvaluatedTeam)
        self._obj0 = self._object_pose()[0] if self._evaluated else None
        self._squeeze = 0.0
        self._below = 0.0
        self._h_load = np.zeros(6)
        self._load_w = 0.0
        self._load_armed = False
        self._lag_max = 0.0
        self._stalled = 0.0
        self._late_ticks = 0
        self._busy = []
        self._busy_t0 = math.nan
        self._n_cmd_sent = 0
        self._n_states = 0
        self._phase = ""
        self._sigma_src = None  # load-free σ at the robots: none before the first tick
        self._sigma_val = None
        self._closing = 1.0  # current scale of the closing command
        self._sig_f = math.nan  # σ low-passed at the operator rate [N]
        self._sig_rate = 0.0  # dσ/dt, low-passed [N/s]
        self._saturated_time = 0.0
        self._saturated_now = False
        self._sat_run = 0
        self._keeper = None
        if cfg.realtime and cfg.keepalive_s > 0 and self._thimble_items:
            from host.session.keepalive import CommandKeeper

            self._keeper = CommandKeeper(max_age_s=cfg.keepalive_s)
        self._device_safe_time = 0.0
        self._grasp_time_th = 0.0
        self._governed_time = 0.0
        self._prev_hand = None
        self._lp_w = None

    def _record_info(self) -> None:
        cfg = self.cfg
        disp = getattr(self.operator, "planned_displacement", None)
        self.recorder.write("/session/info", 0.0, {
            "n_robots": self.n, "operator": self.operator.describe(),
            "thimbles": {name: int(c.device_id) for name, c in self._thimble_items},
            "planned_displacement": None if disp is None else np.asarray(disp, float),
            "normals_inward": self.normals, "p_latch": self.p_latch, "r_o": self.r_o,
            "config": {k: v for k, v in cfg.__dict__.items() if k != "gains"},
            "gains": cfg.gains.__dict__,
            "object_start": None if self._obj0 is None else self._obj0})

    # -------------------------------------------------------------- the loop
    def run(self) -> dict[str, Any]:
        """Run until the end condition; returns (and keeps in ``summary``) the summary dict."""
        cfg = self.cfg
        self.operator.start()
        self._setup()
        self._start_clock()
        k = 0
        t = 0.0
        try:
            while not self._stop:
                t = k * cfg.control_dt
                self._tick(k, t)
                k += 1
                if self._finished(t):
                    break
                if k % self._div_op == 0:  # pacing (at the operator rate)
                    self._pace(t)
        finally:
            self._finish(t)
        return self.summary

    def _start_clock(self) -> None:
        """The ticks' dividers of the control rate, the wall clock's origin, the keep-alive."""
        cfg = self.cfg
        self._div_op = cfg.divider(cfg.operator_rate_hz)
        self._div_th = cfg.divider(cfg.thimble_rate_hz)
        self._div_rec = cfg.divider(cfg.record_hz)
        # what exists now (the team, the model, the clients) is kept out of the collector's
        # full passes, which otherwise stall the loop for ≈ 50 ms now and then; _finish
        # unfreezes
        gc.collect()
        gc.freeze()
        self._wall0 = time.perf_counter()
        self._busy_t0 = self._wall0
        self._pace0 = self._wall0  # the pacing origin: moved on by stalls (module doc)
        if self._keeper is not None:
            self._keeper.start()
        self._last_prog = -1.0
        self._done_at: float | None = None

    def _tick(self, k: int, t: float) -> None:
        """Control step ``k`` at session time ``t``: the operator and thimble periods when
        they fall on it, then the control period."""
        if k % self._div_op == 0:
            self._operator_tick(t)
        if k % self._div_th == 0 and self._thimble_items:
            if not self.thimbles:
                self._thimbles_at_rest()
            else:
                self._thimble_tick(t)
        self._control_tick(t, record=(k % self._div_rec == 0))

    def _finished(self, t: float) -> bool:
        """The end conditions after the tick at ``t``: the duration, or the operator done and
        settled; and the hard stop."""
        cfg = self.cfg
        if cfg.duration_s is not None:
            if t >= cfg.duration_s:
                return True
        elif getattr(self.operator, "done", False) or \
                getattr(self.operator, "finished", False):
            self._done_at = t if self._done_at is None else self._done_at
            if t - self._done_at >= cfg.settle_s:
                return True
        if t >= cfg.max_duration_s:
            log.warning("session reached max_duration_s = %g s", cfg.max_duration_s)
            return True
        return False

    def _pace(self, t: float) -> None:
        """With ``realtime``: sleep until the wall clock reaches ``t``, or count a stall and go
        on from here (module doc); the progress callback at its rate."""
        cfg = self.cfg
        now_w = time.perf_counter()
        self._busy.append(now_w - self._busy_t0)  # this period's work, sleep excluded
        wall = now_w - self._wall0
        lag = now_w - self._pace0 - t
        if cfg.realtime:
            sleep_s, stall_s = pace(lag, cfg.jitter_s)
            if sleep_s > 0:
                time.sleep(sleep_s)
            else:
                self._lag_max = max(self._lag_max, lag)
            if stall_s > 0:  # go on at real-time rate from here (module doc)
                self._stalled += stall_s
                self._pace0 += stall_s
                if stall_s > 0.05:
                    self._late_ticks += 1
        if self.progress is not None and wall - self._last_prog >= 1.0 / cfg.progress_hz:
            self._last_prog = wall
            self.progress(self._progress(t, wall))
        self._busy_t0 = time.perf_counter()

    def _finish(self, t: float) -> None:
        """Stop the keep-alive; the summary, kept and recorded."""
        gc.unfreeze()
        if self._keeper is not None:
            self._keeper.stop()
        wall = time.perf_counter() - self._wall0
        self.summary = self._summary(t, wall)
        if self.recorder is not None:
            self.recorder.write("/session/summary", t, self.summary)

    def _progress(self, t: float, wall: float) -> Progress:
        dz = math.nan
        if self._obj0 is not None:
            dz = float(self._object_pose()[0][2] - self._obj0[2])
        return Progress(t=t, wall=wall, phase=self._phase, squeeze_n=self._squeeze,
                        finger_forces_n=dict(self._fb_forces), object_z=dz,
                        engaged=self.engaged, frozen=self.watch.frozen,
                        feedback_lost={th.name: th.lost for th in self.thimbles})

    def _summary(self, t: float, wall: float) -> dict[str, Any]:
        th = {x.name: {"device_id": x.client.device_id, "feedback_lost_now": x.lost,
                       "lost_events": x.lost_events, "lost_time_s": round(x.lost_time, 3),
                       "ever_received": x.ever, "last_force_n": x.last_force,
                       "force_max_n": x.force_max, "safe_s": round(x.safe_time, 3),
                       "felt_force_error_max": x.felt_err_max}
              for x in self.thimbles}
        for x in self.thimbles:
            try:
                s = x.client.stats()
                th[x.name].update(states_received=s.received, states_lost=s.lost,
                                  commands_sent=s.commands_sent)
            except Exception:  # noqa: BLE001
                pass
        out: dict[str, Any] = {
            "t_end_s": round(t, 4), "wall_s": round(wall, 3),
            "realtime": self.cfg.realtime,
            "realtime_factor": round(t / wall, 3) if wall > 0 else math.nan,
            "max_lag_s": round(self._lag_max, 4), "late_ticks": self._late_ticks,
            "stalled_s": round(self._stalled, 3),
            "loop_busy": busy_figures(self._busy, self._div_op * self.cfg.control_dt),
            "n_robots": self.n, "operator": self.operator.describe(),
            "operator_freezes": self.watch.freezes,
            "operator_frozen_time_s": round(self.watch.frozen_time, 3),
            "feedback_lost": any(x.lost_events > 0 or x.lost for x in self.thimbles)
            or (bool(self._thimble_items) and not self.thimbles),
            "thimbles": th, "thimble_commands_sent": self._n_cmd_sent,
            "s_d": self.s_d, "engaged_at_end": self.engaged,
            "rendering": self.cfg.rendering,
            "commands_kept_alive": 0 if self._keeper is None else self._keeper.resent,
            "device_safe_s": round(self._device_safe_time, 3),
            "rendering_saturated_s": round(self._saturated_time, 3),
            "felt_force_error_max": max((x.felt_err_max for x in self.thimbles), default=0.0),
            "events": [{"t": round(a, 4), "kind": b, **c} for a, b, c in self.events][:200],
        }
        if self._obj0 is not None:
            p, _ = self._object_pose()
            out["object_displacement_m"] = (p - self._obj0).tolist()
        if isinstance(self.team, EvaluatedTeam):
            out["torque_clips"] = int(self.team.clip_count)
        return out
