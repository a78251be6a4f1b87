"""The session's control tick (1 kHz): observe the team, step the reference integrator with
the commanded subtask velocities (first-order hold between operator samples), the squeeze
preload and the load feed-forward, one ``TeamController.step``, apply the torques, step the
team; then the pads' squeeze, σ and the clutch. The module doc of :mod:`host.session.loop`
describes the whole loop (and the load compensation)."""

from __future__ import annotations

import numpy as np

from host.controller.filters import first_order_hold, load_filter_step, ramp_step
from host.controller.team_controller import ControlOutput, SubtaskReference
from host.session.state import SessionState
from host.session.steps import engage_update, squeeze_forces
from host.team.interface import EvaluatedTeam, TeamObservation

__all__ = ["ControlTick"]


class ControlTick(SessionState):
    """The control period of :class:`host.session.loop.TeleopSession`."""

    def _control_tick(self, t: float, record: bool) -> ControlOutput:
        cfg = self.cfg
        obs = self.team.observe()
        self._obs = obs
        tau_since = t - self.t_cmd
        v_c = first_order_hold(self.v_c_cmd, self.a_c_cmd, tau_since, 1.0 / cfg.operator_rate_hz)
        ref = self.integ.step(cfg.control_dt, v_c_d=v_c, v_r_d=self.v_r_cmd,
                              dv_c_d=self.a_c_cmd)
        q_r_d = self._preload.update(obs.p, self._squeeze)
        if q_r_d is not None:
            ref.q_r_d = q_r_d
        a_ff = self._load_feedforward(cfg.control_dt)
        if a_ff is not None:
            ref.dv_c_d = ref.dv_c_d + a_ff
        out = self.ctl.step(obs, ref)
        if a_ff is not None:
            ref.dv_c_d = ref.dv_c_d - a_ff
        self.team.apply(out.tau)
        self.team.step()
        self._out = out
        sq = squeeze_forces(obs.h_m, self.normals)
        self._squeeze = float(np.mean(sq))
        self._sigma_src = (obs.h_m, obs.p)  # σ_lf when asked for (SessionState._sigma_lf)
        self._sigma_val = None
        eng, self._below = engage_update(self.engaged, self._below, self._squeeze,
                                         cfg.control_dt, cfg.engage_force_n,
                                         cfg.release_force_n, cfg.release_hold_s)
        if eng != self.engaged:
            self.engaged = eng
            self._event(t, "engaged" if eng else "released", squeeze_n=self._squeeze)
            if not eng:
                self.v_c_cmd = np.zeros(6)
                self.a_c_cmd = np.zeros(6)
        if record and self.recorder is not None:
            self._record_control(t, obs, out, ref, sq)
        return out

    def _load_feedforward(self, dt: float) -> np.ndarray | None:
        """M_c⁻¹ h_ff with h_ff = −w LP(h_c^m) from the previous step (see the module doc)."""
        cfg = self.cfg
        if not cfg.load_compensation or self._out is None:
            return None
        self._h_load = load_filter_step(self._h_load, self._out.h_c_m, dt, cfg.load_filter_hz)
        if not self.engaged:
            self._load_armed = False
        elif float(np.linalg.norm(self.v_c_cmd[:3])) > cfg.load_arm_speed:
            self._load_armed = True
        target = 1.0 if self._load_armed else 0.0
        self._load_w = ramp_step(self._load_w, target, dt / cfg.load_ramp_s)
        if self._load_w <= 0.0:
            return None
        h_ff = -self._load_w * self._h_load
        return np.linalg.solve(self._out.M_c, h_ff)

    def _record_control(self, t: float, obs: TeamObservation, out: ControlOutput,
                        ref: SubtaskReference, sq: np.ndarray) -> None:
        rec = self.recorder
        rec.write("/robots/state", t, {"t": t, "q": obs.q, "dq": obs.dq, "p": obs.p,
                                       "quat": obs.quat, "v": obs.v, "tau": out.tau})
        rec.write("/robots/wrench", t, {"t": t, "h_m": obs.h_m, "squeeze": sq,
                                        "normals": self.normals})
        rec.write("/subtask/state", t, {
            "t": t, "p_c": out.p_c, "q_c": out.q_c, "v_c": out.v_c, "p_c_d": ref.p_c_d,
            "v_c_d": ref.v_c_d, "dv_c_d": ref.dv_c_d, "p_r": out.p_r, "v_r": out.v_r,
            "p_r_d": ref.p_r_d, "v_r_d": ref.v_r_d, "h_c_m": out.h_c_m, "h_r_m": out.h_r_m,
            "e_c": out.e_c, "squeeze_mean": float(np.mean(sq)), "engaged": self.engaged,
            "sigma": self._sigma_lf, "closing_scale": self._closing,
            "load_ff": -self._load_w * self._h_load,
            "frozen": self.integ.frozen, "phase": self._phase,
            "energy": {"potential_c": out.energy.potential_c,
                       "potential_r": out.energy.potential_r,
                       "kinetic": out.energy.kinetic}})
        team = self.team
        if isinstance(team, EvaluatedTeam):
            p, q = team.object_pose()
            rec.write("/sim/object", t, {"t": t, "position": p, "quat": q,
                                         "velocity": team.object_velocity(),
                                         "pad_forces": team.pad_contact_forces(),
                                         "on_support": bool(team.object_on_support())})
