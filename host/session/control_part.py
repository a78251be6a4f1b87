"""The session's control period (1 kHz): the one control tick of ``host.controller.tick`` with
the session's inputs, then the pads' squeeze, σ and the clutch.

In: the operator's latest :class:`SubtaskCommand` (held by a first-order hold between operator
samples), the integrator frozen or not. Out: a :class:`ControlSample` per period (the
observation the law read, its output and reference, the squeeze, the clutch) and the load-free
σ when asked for. The session's module doc (``host.session.loop``) describes the load
feed-forward, the moment preload and the clutch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.controller.filters import first_order_hold
from host.controller.grasp import LoadCompensation, MomentPreload
from host.controller.mappings import internal_force_load_free
from host.controller.reference import SubtaskReference
from host.controller.team_controller import ControlOutput, TeamController
from host.controller.tick import ControlTick
from host.session.config import SessionConfig
from host.session.events import EventLog
from host.session.latch import GraspLatch
from host.session.steps import engage_update, squeeze_forces
from host.team.interface import RobotTeam, TeamObservation

__all__ = ["SubtaskCommand", "ControlSample", "ControlPart"]


@dataclass(frozen=True)
class SubtaskCommand:
    """The commanded subtask velocities at time ``t`` (world frame, SI): v_c^d (6,), its
    derivative v̇_c^d (6,) and v_r^d (N − 1, 6)."""

    v_c: np.ndarray
    a_c: np.ndarray
    v_r: np.ndarray
    t: float

    @classmethod
    def rest(cls, n_robots: int, t: float = 0.0) -> SubtaskCommand:
        return cls(np.zeros(6), np.zeros(6), np.zeros((n_robots - 1, 6)), t)

    def without_cooperative(self) -> SubtaskCommand:
        """The same with v_c^d = v̇_c^d = 0 (the clutch released)."""
        return SubtaskCommand(np.zeros(6), np.zeros(6), self.v_r, self.t)


@dataclass(frozen=True)
class ControlSample:
    """One control period: what the law read and did, and the pads' squeeze."""

    t: float  # session time [s]
    obs: TeamObservation  # the observation the law read
    out: ControlOutput
    ref: SubtaskReference  # the integrator's live reference (copy to keep it)
    squeeze: np.ndarray  # each pad's squeeze −h_m,i · n̂_i [N]  # (N,)
    squeeze_mean: float  # [N]
    engaged: bool  # the clutch after this period
    frozen: bool  # the reference frozen (operator stale)


class ControlPart:
    """The control period of a session over ``team`` with ``controller``, latched in ``latch``.

    The load feed-forward follows h_c^m from the start, is armed once the clutch is engaged and
    the operator first commands a move, and is disarmed when the clutch releases (module doc of
    ``host.session.loop``).
    """

    def __init__(self, team: RobotTeam, controller: TeamController, latch: GraspLatch,
                 cfg: SessionConfig, events: EventLog) -> None:
        self.cfg = cfg
        self.latch = latch
        self._events = events
        load = (LoadCompensation(cfg.load_filter_hz, cfg.load_ramp_s, track_unarmed=True)
                if cfg.load_compensation else None)
        self.load = load
        self.tick_ = ControlTick(team, controller, controller.integrator(latch.ref),
                                 latch.obs, load)
        # N >= 3: the squeeze's pad moments cancelled on q_r^d (host.controller.grasp)
        self.preload = MomentPreload(latch.obs.quat, latch.normals, cfg.gains.kappa_r)
        self.command = SubtaskCommand.rest(latch.n_robots)
        self.engaged = False
        self.squeeze_mean = 0.0  # mean measured squeeze of the last period [N]
        self._below = 0.0  # time below the release force [s]
        self._sigma_src: tuple[np.ndarray, np.ndarray] | None = None
        self._sigma_val: float | None = None
        self.last: ControlSample | None = None

    # -- inputs
    def set_command(self, cmd: SubtaskCommand) -> None:
        self.command = cmd

    def freeze(self) -> None:
        """Operator stale: hold the reference (the grasp kept)."""
        self.tick_.integrator.freeze()

    def resume(self) -> None:
        self.tick_.integrator.resume()

    @property
    def frozen(self) -> bool:
        return self.tick_.integrator.frozen

    # -- the period
    def tick(self, t: float) -> ControlSample:
        cfg = self.cfg
        cmd = self.command
        tick = self.tick_
        v_c = first_order_hold(cmd.v_c, cmd.a_c, t - cmd.t, 1.0 / cfg.operator_rate_hz)
        q_r_d = self.preload.update(tick.obs.p, self.squeeze_mean)
        self._arm_load()
        res = tick.step(v_c_d=v_c, dv_c_d=cmd.a_c, v_r_d=cmd.v_r, q_r_d=q_r_d)
        sq = squeeze_forces(res.obs.h_m, self.latch.normals)
        self.squeeze_mean = float(np.mean(sq))
        self._sigma_src = (res.obs.h_m, res.obs.p)  # σ_lf when asked for (sigma_lf)
        self._sigma_val = None
        self._clutch(t)
        self.last = ControlSample(t=t, obs=res.obs, out=res.out, ref=res.ref, squeeze=sq,
                                  squeeze_mean=self.squeeze_mean, engaged=self.engaged,
                                  frozen=self.frozen)
        return self.last

    def _arm_load(self) -> None:
        load = self.load
        if load is None:
            return
        if not self.engaged:
            load.disarm()
        elif float(np.linalg.norm(self.command.v_c[:3])) > self.cfg.load_arm_speed:
            load.arm()

    def _clutch(self, t: float) -> None:
        cfg = self.cfg
        eng, self._below = engage_update(self.engaged, self._below, self.squeeze_mean,
                                         cfg.control_dt, cfg.engage_force_n,
                                         cfg.release_force_n, cfg.release_hold_s)
        if eng != self.engaged:
            self.engaged = eng
            self._events(t, "engaged" if eng else "released", squeeze_n=self.squeeze_mean)
            if not eng:
                self.command = self.command.without_cooperative()

    # -- outputs read at other rates
    def sigma_lf(self) -> float:
        """Load-free σ at the robots [N] of the last period (NaN before the first), computed
        when first asked for: the operator, thimble and recording ticks read it at their
        rates, not every control period."""
        if self._sigma_val is None:
            src = self._sigma_src
            self._sigma_val = (math.nan if src is None else
                               internal_force_load_free(src[0], src[1], self.latch.n_out))
        return self._sigma_val

    @property
    def load_ff(self) -> np.ndarray:
        """The load feed-forward h_ff now (6,) [N; N m] (zeros without it)."""
        return np.zeros(6) if self.load is None else self.load.h_ff

    @property
    def out(self) -> ControlOutput | None:
        return self.tick_.out
