"""One control period of the team, the same for the teleoperation session and experiments (i)–(iii).

:meth:`ControlTick.step`, in this order (world frame, SI):

1. the reference integrator advances x_c^d, x_r^d by dt with the commanded subtask velocities
   v_c^d, v̇_c^d, v_r^d (``host.controller.reference``); a caller may replace q_r^d (the
   session's moment preload, ``host.controller.grasp.MomentPreload``);
2. the load feed-forward (not in the paper, ``host.controller.grasp.LoadCompensation``): from
   the previous period's h_c^m, h_ff is added as M_c⁻¹ h_ff to the v̇_c^d that (20) feeds
   forward as M_c v̇_c^d, so that h_c^cmd gains exactly h_ff; the reference keeps its own
   v̇_c^d (it is restored after the law);
3. the law (7)–(25) on the newest observation (``TeamController.step``);
4. the torques applied and the team stepped one period;
5. the next observation, with the wrist tare ``h_bias`` subtracted from h^m once it is set
   (what the next period's law reads).

The observation is taken once per period, after the step, so that a simulated team's sensor
noise is drawn once per period whoever drives the tick.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from host.controller.grasp import LoadCompensation
from host.controller.reference import ReferenceIntegrator, SubtaskReference
from host.controller.team_controller import ControlOutput, TeamController
from host.team.interface import RobotTeam, TeamObservation

__all__ = ["ControlTick", "TickResult"]


@dataclass(frozen=True)
class TickResult:
    """What one period did: the observation the law read, its output and the reference it
    tracked (the integrator's live reference: copy it to keep it past the next period)."""

    obs: TeamObservation
    out: ControlOutput
    ref: SubtaskReference


class ControlTick:
    """The team, its controller and the reference integrator, stepped one period at a time.

    Args:
        team: the robot team (its ``dt`` is the control period).
        controller: a latched ``TeamController``.
        integrator: the reference integrator (``controller.integrator(ref)``).
        obs: the team's observation now (the first period's law reads it).
        load: the load feed-forward, or None for none.
    """

    def __init__(self, team: RobotTeam, controller: TeamController,
                 integrator: ReferenceIntegrator, obs: TeamObservation,
                 load: LoadCompensation | None = None) -> None:
        self.team = team
        self.controller = controller
        self.integrator = integrator
        self.load = load
        self.dt = float(team.dt)
        self.obs = obs  #: the newest observation (what the next period's law reads)
        self.out: ControlOutput | None = None  #: the last period's output
        #: wrist F/T tare [N; N m] subtracted from h^m of every observation taken from now on
        self.h_bias = np.zeros((team.n_robots, 6))  # (N, 6)
        #: wall time spent so far in the law (integrator, feed-forward, (7)–(25)) and in the
        #: team (apply, step, observe) [s] (the session's stage figures)
        self.law_s = 0.0
        self.team_s = 0.0

    def step(self, v_c_d: np.ndarray | None = None, dv_c_d: np.ndarray | None = None,
             v_r_d: np.ndarray | None = None, q_r_d: np.ndarray | None = None) -> TickResult:
        """One control period (module doc). Commands left None keep the integrator's previous
        ones (``ReferenceIntegrator.step``); ``q_r_d`` (N−1, 4) replaces the reference's
        relative orientations for this and later periods."""
        t0 = time.perf_counter()
        ref = self.integrator.step(self.dt, v_c_d, v_r_d, dv_c_d)
        if q_r_d is not None:
            ref.q_r_d = q_r_d
        a_ff = None
        if self.load is not None and self.out is not None:
            h_ff = self.load.step(self.out.h_c_m, self.dt)
            if h_ff is not None:  # M_c⁻¹ h_ff on top of v̇_c^d: (20) then adds exactly h_ff
                a_ff = np.linalg.solve(self.out.M_c, h_ff)
                ref.dv_c_d = ref.dv_c_d + a_ff
        obs = self.obs
        out = self.controller.step(obs, ref)
        if a_ff is not None:
            ref.dv_c_d = ref.dv_c_d - a_ff
        t1 = time.perf_counter()
        self.team.apply(out.tau)
        self.team.step()
        self.out = out
        self.obs = self._observe()
        t2 = time.perf_counter()
        self.law_s += t1 - t0
        self.team_s += t2 - t1
        return TickResult(obs=obs, out=out, ref=ref)

    def _observe(self) -> TeamObservation:
        obs = self.team.observe()
        if np.any(self.h_bias):
            obs = dataclasses.replace(obs, h_m=obs.h_m - self.h_bias)
        return obs
