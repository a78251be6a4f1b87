"""What a session records, on which channel, from the parts' outputs (docs/session.md lists the
channels and their fields; docs/recording.md the file).

:class:`SessionRecording` takes the parts' reports (it reads nothing else of the session) and
writes them on a recorder (``host.recording``: in this process, or handed to a child process
that encodes and writes). Every State a thimble publishes also reaches it from the link's
receive thread (``/thimble/<name>/device``), so the recording holds what the devices did while
the loop stalled.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pi_thimble.protocol import State

from host.operators.base import OperatorSample, OperatorSource
from host.recording.recorder import MessageSink
from host.session.control_part import ControlPart, ControlSample
from host.session.latch import GraspLatch
from host.session.operator_part import OperatorPart
from host.session.thimble_part import ThimbleReport
from host.team.interface import EvaluatedTeam, RobotTeam

__all__ = ["SessionRecording"]


class SessionRecording:
    """The session's channels on ``recorder`` (module doc)."""

    def __init__(self, recorder: MessageSink, team: RobotTeam) -> None:
        self.rec = recorder
        self.team = team
        self._evaluated = team if isinstance(team, EvaluatedTeam) else None
        self._clock_t = 0.0  # the loop's last session time [s] (device States' log time)

    # -- once
    def info(self, *, latch: GraspLatch, operator: OperatorSource, thimbles: dict[str, int],
             config: dict[str, Any], gains: dict[str, Any],
             object_start: np.ndarray | None) -> None:
        disp = getattr(operator, "planned_displacement", None)
        self.rec.write("/session/info", 0.0, {
            "n_robots": latch.n_robots, "operator": operator.describe(),
            "thimbles": thimbles,
            "planned_displacement": None if disp is None else np.asarray(disp, float),
            "normals_inward": latch.normals, "p_latch": latch.p_latch, "r_o": latch.r_o,
            "config": config, "gains": gains, "object_start": object_start})

    def flush(self) -> None:
        """Hand over what the recorder holds, without waiting (a recorder process)."""
        flush = getattr(self.rec, "flush", None)
        if flush is not None:
            flush()

    def handover(self) -> dict[str, Any]:
        """What the recorder took and dropped so far (the session's summary)."""
        fig = getattr(self.rec, "handover", None)
        out: dict[str, Any] = dict(fig()) if fig is not None else {"dropped": {},
                                                                   "dropped_total": 0}
        out["messages"] = sum(getattr(self.rec, "counts", {}).values())
        return out

    def live_view_s(self) -> float:
        """Wall time the live view took of the recording calls so far [s] (0 without)."""
        return float(getattr(self.rec, "spent_s", 0.0))

    def event(self, t: float, kind: str, info: dict[str, Any]) -> None:
        self.rec.write("/session/events", t, {"t": t, "kind": kind, **info})

    def summary(self, t: float, summary: dict[str, Any]) -> None:
        self.rec.write("/session/summary", t, summary)

    # -- the operator period
    def operator_sample(self, t: float, sample: OperatorSample) -> None:
        self.rec.write("/operator", t, sample)

    def command(self, t: float, control: ControlPart, operator: OperatorPart) -> None:
        cmd = control.command
        self.rec.write("/subtask/command", t, {
            "t": t, "v_c_d": cmd.v_c, "dv_c_d": cmd.a_c, "v_r_d": cmd.v_r,
            "frozen": control.frozen, "engaged": control.engaged, "phase": operator.phase,
            "s_d": operator.s_d if operator.s_d is not None else math.nan})

    # -- the control period (at the recording rate)
    def control(self, t: float, c: ControlSample, *, sigma: float, closing: float,
                load_ff: np.ndarray, phase: str, normals: np.ndarray) -> None:
        rec, obs, out, ref = self.rec, c.obs, c.out, c.ref
        self._clock_t = t
        rec.write("/robots/state", t, {"t": t, "q": obs.q, "dq": obs.dq, "p": obs.p,
                                       "quat": obs.quat, "v": obs.v, "tau": out.tau})
        rec.write("/robots/wrench", t, {"t": t, "h_m": obs.h_m, "squeeze": c.squeeze,
                                        "normals": normals})
        rec.write("/subtask/state", t, {
            "t": t, "p_c": out.p_c, "q_c": out.q_c, "v_c": out.v_c, "p_c_d": ref.p_c_d,
            "v_c_d": ref.v_c_d, "dv_c_d": ref.dv_c_d, "p_r": out.p_r, "v_r": out.v_r,
            "p_r_d": ref.p_r_d, "v_r_d": ref.v_r_d, "h_c_m": out.h_c_m, "h_r_m": out.h_r_m,
            "e_c": out.e_c, "squeeze_mean": c.squeeze_mean, "engaged": c.engaged,
            "sigma": sigma, "closing_scale": closing, "load_ff": load_ff,
            "frozen": c.frozen, "phase": phase,
            "energy": {"potential_c": out.energy.potential_c,
                       "potential_r": out.energy.potential_r,
                       "kinetic": out.energy.kinetic}})
        team = self._evaluated
        if team is not None:
            p, q = team.object_pose()
            rec.write("/sim/object", t, {"t": t, "position": p, "quat": q,
                                         "velocity": team.object_velocity(),
                                         "pad_forces": team.pad_contact_forces(),
                                         "on_support": bool(team.object_on_support())})

    # -- the thimble period
    def thimbles(self, t: float, report: ThimbleReport, closing: float) -> None:
        rec = self.rec
        for r in report.states:
            st = r.state
            rec.write(f"/thimble/{r.thimble.name}/state", t, {
                **_state_fields(st), "t": t,
                "age": math.nan if r.age is None else r.age, "feedback_lost": r.lost})
        for c in report.commands:
            cmd = c.command
            rec.write(f"/thimble/{c.thimble.name}/command", t, {
                "t": t, "device_id": cmd.device_id, "seq": cmd.seq, "t_host": cmd.t_host,
                "alpha": cmd.alpha, "beta": cmd.beta, "d": cmd.d, "ttl": cmd.ttl,
                "mode": cmd.mode.name, "f_t": c.f_t, "clipped": c.clipped,
                "force_target": cmd.force_target, "force_asked": c.asked,
                "sigma": report.sigma, "closing_scale": closing})

    def device_sink(self, name: str):  # noqa: ANN201 - a StateSink (host.session.ledger)
        """A sink for the ledger of thimble ``name``: every State it publishes, recorded from
        the receive thread at the loop's latest session time (``t_rx``: host monotonic)."""
        channel = f"/thimble/{name}/device"

        def sink(st: State, t_rx: float) -> None:
            self.rec.write(channel, self._clock_t, {**_state_fields(st), "t_rx": t_rx})

        return sink


def _state_fields(st: State) -> dict[str, Any]:
    return {"device_id": st.device_id, "seq": st.seq, "t_device": st.t_device,
            "force": st.force, "adc_raw": st.adc_raw, "alpha": st.alpha,
            "beta": st.beta, "d": st.d, "pulses_us": list(st.pulses_us),
            "mode": st.mode.name, "reason": st.reason.name,  # names, for viewers
            "rejected": list(st.rejected), "watchdog_trips": st.watchdog_trips,
            "overruns": st.overruns, "flags": int(st.flags),
            "force_target": st.force_target, "force_max": st.force_max}
