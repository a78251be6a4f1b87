"""The teleoperation session's configuration and the state its ticks share.

:class:`SessionConfig` holds the rates, watchdogs, filters and scalings; :class:`SessionState`
declares, in one place, every attribute the session keeps between ticks (set by
:meth:`host.session.loop.TeleopSession._setup`) and the few helpers every tick uses
(events, σ_max, the thimbles' assignment to fingertips). The ticks themselves are in
:mod:`host.session.operator_tick` (operator → forward mapping),
:mod:`host.session.thimble_tick` (thimbles → backward mapping → commands) and
:mod:`host.session.control_tick` (the 1 kHz control step); the loop is
:mod:`host.session.loop`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from pi_thimble.defaults import COMMAND_TTL_S

from host.controller.filters import Butterworth
from host.controller.grasp import MomentPreload
from host.controller.team_controller import (
    ControlOutput,
    Gains,
    ReferenceIntegrator,
    TeamController,
)
from host.operators.base import OperatorSample, OperatorSource
from host.session.steps import OperatorWatch
from host.team.interface import EvaluatedTeam, RobotTeam, TeamObservation

if TYPE_CHECKING:
    from host.controller.mappings import ThimbleLimits
    from host.session.keepalive import CommandKeeper

__all__ = ["SessionConfig", "SessionState", "TrackedThimble"]

#: the session's one logger (every part of the tick logs under it)
LOGGER = "host.session.loop"


@dataclass(frozen=True)
class SessionConfig:
    """Rates, watchdogs, filters and scalings of a session (SI units)."""

    control_dt: float = 1e-3  # control period [s] (the team's dt must match)
    operator_rate_hz: float = 100.0  # forward mapping rate [Hz]
    thimble_rate_hz: float = 100.0  # backward mapping / thimble command rate [Hz]
    operator_timeout_s: float = 0.1  # operator sample older than this → freeze [s]
    thimble_stale_s: float = 0.15  # thimble state older than this → feedback lost [s]
    thimble_ttl_s: float = COMMAND_TTL_S  # command time-to-live [s]
    realtime: bool = True  # pace t to the wall clock
    #: with ``realtime``: a lag behind the wall clock up to this is jitter, made up in the
    #: next periods; a longer one is a stall, not made up (module doc of host.session.loop)
    jitter_s: float = 0.01
    duration_s: float | None = None  # stop at t = duration (None: operator done + settle)
    settle_s: float = 1.0  # run on after the operator says it is done [s]
    max_duration_s: float = 120.0  # hard stop [s]
    velocity_cutoff_hz: float = 2.0  # cooperative fingertip-velocity low-pass [Hz]
    velocity_order: int = 4  # its order (Butterworth)
    relative_cutoff_hz: float = 2.0  # relative (aperture) low-pass [Hz]
    relative_order: int = 4
    engage_force_n: float = 5.0  # cooperative mapping engages above this squeeze [N]
    release_force_n: float = 2.0  # ... and releases below it [N]
    release_hold_s: float = 0.3  # ... held that long [s]
    s_h: float = 4.7 / 30.0  # force scaling of (31), rendered / robot
    k_t: float = 2e-3  # fingertip compliance [m/N]
    pad_offset_m: float = 5e-4  # platform travel before it touches the pad [m]
    pad_offset_ramp_n: float = 1.0  # rendered internal force over which it is ramped in [N]
    s_d: float | None = None  # motion scaling of (30) (None: r_o / r_vo at the start)
    rendering: str = "force"  # "force": FORCE commands closed on the FSR; "pose": open loop
    closing_band: float = 0.05  # closing scaled to 0 over the last 5 % below σ_max [-]
    closing_lead_s: float = 0.4  # ... judged on σ + σ̇·this (the squeeze lags the command) [s]
    squeeze_backoff: float = 0.001  # above σ_max: opening at this rate per N of excess [m/s/N]
    #: the closing command (30) turned into a pure squeeze (every pad along its own normal)
    #: as the low-passed squeeze rises to this; blended linearly below it (module doc of
    #: host.session.loop; grasp.as_pure_squeeze) [N]
    squeeze_shape_n: float = 1.5
    keepalive_s: float = 0.5  # re-send thimble commands across loop stalls this long [s]
    #: after a thimble's feedback comes back, its reported force_max is not taken for this
    #: long (a restarted device re-learns the finger and reports too little meanwhile, which
    #: made the squeeze governor open the grasp); the last maximum before the loss is kept [s]
    rejoin_hold_s: float = 0.5
    # (host.session.keepalive; 0: off; only with realtime)
    render_external: bool = False  # also render h_c^m (the load) on the fingers (31)
    load_compensation: bool = True  # feed the measured external wrench forward (see module)
    load_filter_hz: float = 20.0  # its first-order low-pass [Hz]
    load_ramp_s: float = 0.1  # its fade in/out when the clutch engages/releases [s]
    load_arm_speed: float = 1e-4  # ... armed once the commanded object speed exceeds this [m/s]
    record_hz: float = 200.0  # rate of /robots/* and /subtask/state in the recording [Hz]
    progress_hz: float = 4.0  # progress callback rate [Hz wall]
    gains: Gains = field(default_factory=Gains)

    def __post_init__(self) -> None:
        for name in ("control_dt", "operator_rate_hz", "thimble_rate_hz", "operator_timeout_s",
                     "thimble_stale_s", "thimble_ttl_s", "velocity_cutoff_hz",
                     "relative_cutoff_hz", "record_hz", "progress_hz", "max_duration_s",
                     "squeeze_shape_n"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SessionConfig.{name} = {v!r}; allowed: a finite number > 0")
        for name, rate in (("operator_rate_hz", self.operator_rate_hz),
                           ("thimble_rate_hz", self.thimble_rate_hz),
                           ("record_hz", self.record_hz)):
            div = 1.0 / (rate * self.control_dt)
            if abs(div - round(div)) > 1e-6 or round(div) < 1:
                raise ValueError(f"SessionConfig.{name} = {rate!r} Hz; allowed: a whole "
                                 f"divisor of the control rate {1 / self.control_dt:g} Hz")
        for name in ("velocity_order", "relative_order"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v > 8:
                raise ValueError(f"SessionConfig.{name} = {v!r}; allowed: an integer 1..8")
        if not 0 <= self.release_force_n < self.engage_force_n:
            raise ValueError(f"SessionConfig.release_force_n = {self.release_force_n!r}, "
                             f"engage_force_n = {self.engage_force_n!r}; allowed: "
                             "0 <= release < engage [N]")
        if self.rendering not in ("force", "pose"):
            raise ValueError(f"SessionConfig.rendering = {self.rendering!r}; allowed: "
                             "'force', 'pose'")
        if not (isinstance(self.rejoin_hold_s, int | float)
                and 0 <= self.rejoin_hold_s < math.inf):
            raise ValueError(f"SessionConfig.rejoin_hold_s = {self.rejoin_hold_s!r}; allowed: "
                             "a finite number >= 0 [s]")
        if not (isinstance(self.jitter_s, int | float) and 0 <= self.jitter_s < math.inf):
            raise ValueError(f"SessionConfig.jitter_s = {self.jitter_s!r}; allowed: a finite "
                             "number >= 0 [s]")
        if self.pad_offset_m < 0 or self.pad_offset_ramp_n <= 0:
            raise ValueError("SessionConfig.pad_offset_m must be >= 0 m and "
                             "pad_offset_ramp_n > 0 N")

    def divider(self, rate_hz: float) -> int:
        return int(round(1.0 / (rate_hz * self.control_dt)))


def _mapping():
    from host.controller import mappings

    return mappings


def _rendering():
    from host.controller import rendering

    return rendering


@dataclass
class TrackedThimble:
    """What the session knows of one thimble: its client, its fingertip, its watchdog and
    the figures of its summary."""

    name: str
    client: Any  # host.bridge.client.ThimbleClient
    finger: int  # index into the operator's fingertips
    lost: bool = True
    ever: bool = False
    lost_events: int = 0
    lost_time: float = 0.0
    last_force: float = math.nan
    never_warned: bool = False
    force_max: float | None = None  # last renderable maximum it reported [N]
    back_at: float = -math.inf  # session time its feedback last came back [s]
    safe_time: float = 0.0  # time in SAFE (or FAULT) while the team held the object [s]
    saturated_time: float = 0.0  # time its rendering was clipped while holding [s]
    felt_err_max: float = 0.0  # worst |felt − asked| while holding [N]
    asked: float = math.nan  # the force the mapping asked last [N]


class SessionState:
    """Every attribute a session keeps between ticks, and the helpers the ticks share.

    The attributes are set by ``TeleopSession.__init__`` and ``TeleopSession._setup``; the
    tick mix-ins (operator, thimbles, control) read and write them.
    """

    # -- given (TeleopSession.__init__)
    cfg: SessionConfig
    team: RobotTeam
    operator: OperatorSource
    recorder: Any  # host.recording.recorder.Recorder, or None
    on_event: Callable[[float, str, dict], None] | None
    events: list[tuple[float, str, dict]]
    n: int  # robots
    ctl: TeamController
    _stepped: bool  # the operator is stepped on the session clock
    _thimble_items: list[tuple[str, Any]]  # (name, ThimbleClient) as given

    # -- the grasp, latched at the start
    _obs: TeamObservation
    integ: ReferenceIntegrator
    normals: np.ndarray  # inward normals n̂_i at latch (N, 3)
    _preload: MomentPreload
    p_latch: np.ndarray  # (N, 3)
    r_o: float
    n_out: np.ndarray  # outward normals (N, 3)
    _evaluated: bool
    _obj0: np.ndarray | None  # the object's start position (evaluated teams)
    _t0_obs: float

    # -- operator and forward mapping (host.session.operator_tick)
    watch: OperatorWatch
    prev_sample: OperatorSample | None
    _cur_sample: OperatorSample | None = None
    _phase: str
    _fs: float  # operator rate [Hz]
    _lp_c: Butterworth | None
    _lp_r: Butterworth | None
    _lp_w: Butterworth | None
    _prev_hand: tuple[float, np.ndarray] | None
    _v_c_f_prev: np.ndarray | None
    v_c_cmd: np.ndarray  # commanded cooperative velocity (6,)
    a_c_cmd: np.ndarray  # ... and its acceleration (6,)
    v_r_cmd: np.ndarray  # commanded relative velocities (N − 1, 6)
    t_cmd: float  # time of the last command [s]
    s_d: float | None
    _closing: float  # current scale of the closing command
    _sig_f: float  # σ low-passed at the operator rate [N]
    _sig_rate: float  # dσ/dt, low-passed [N/s]

    # -- thimbles and backward mapping (host.session.thimble_tick)
    thimbles: list[TrackedThimble]
    thimble_limits: ThimbleLimits
    _keeper: CommandKeeper | None
    _last_tips: np.ndarray | None = None
    _fb_forces: dict[str, float]
    _sigma: float
    _n_cmd_sent: int
    _n_states: int
    _device_safe_time: float
    _grasp_time_th: float
    _governed_time: float
    _saturated_time: float
    _saturated_now: bool
    _sat_run: int

    # -- control (host.session.control_tick)
    _out: ControlOutput | None
    engaged: bool
    _squeeze: float  # mean measured squeeze [N]
    _below: float  # time below the release force [s]
    #: the last control tick's measured wrenches and positions, for the load-free σ
    _sigma_src: tuple[np.ndarray, np.ndarray] | None
    _sigma_val: float | None  # σ of _sigma_src once asked for
    _h_load: np.ndarray
    _load_w: float
    _load_armed: bool

    # -- pacing (host.session.loop)
    _lag_max: float
    _stalled: float
    _late_ticks: int
    _busy: list[float]  # compute time of each pacing period (operator period) [s]
    _busy_t0: float  # when the current pacing period's work began (wall) [s]


    @property
    def _sigma_lf(self) -> float:
        """Load-free σ at the robots [N] of the last control tick (NaN before the first),
        computed when first asked for: the operator, thimble and recording ticks read it at
        their rates, not every control period."""
        if self._sigma_val is None:
            src = self._sigma_src
            self._sigma_val = (math.nan if src is None else
                               _mapping().internal_force_load_free(src[0], src[1], self.n_out))
        return self._sigma_val
    def _event(self, t: float, kind: str, **info: Any) -> None:
        self.events.append((t, kind, info))
        if self.recorder is not None:
            self.recorder.write("/session/events", t, {"t": t, "kind": kind, **info})
        if self.on_event is not None:
            self.on_event(t, kind, info)

    def _object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        team = self.team
        assert isinstance(team, EvaluatedTeam)  # only called when self._evaluated
        return team.object_pose()

    def _assign_thimbles(self, sample: OperatorSample) -> None:
        names = list(sample.fingertip_names)
        used: set[int] = set()
        for k, (name, client) in enumerate(self._thimble_items):
            idx = names.index(name) if name in names else None
            if idx is None or idx in used:
                idx = next((i for i in range(len(names)) if i not in used), k % len(names))
            used.add(idx)
            self.thimbles.append(TrackedThimble(name, client, idx))

    def _sigma_max(self) -> float:
        """σ_max [N]: the squeeze the thimbles can still render (rendering module doc)."""
        cfg = self.cfg
        rd = _rendering()
        if cfg.rendering == "pose":
            return rd.pose_squeeze_limit(self.thimble_limits, cfg.s_h, cfg.k_t, cfg.pad_offset_m)
        # the last maximum each thimble reported (kept while its feedback is stale: a stalled
        # link must not lift the limit)
        return rd.squeeze_limit((th.force_max for th in self.thimbles), cfg.s_h)
