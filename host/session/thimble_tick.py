"""The session's thimble tick (100 Hz): read each thimble's State (watchdog: stale → feedback
lost), feed the FSR forces back to the operator, the backward mapping (31)–(32) of the latest
measured wrenches, the rendering (a FORCE command closed on the FSR, or the open-loop pose
mapping) and one command per thimble, kept alive across loop stalls. The module doc of
:mod:`host.session.loop` describes the whole loop."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from host.operators.base import FeedbackSink
from host.session.state import (
    LOGGER,
    SessionState,
    TrackedThimble,
    _mapping,
    _rendering,
)
from host.session.steps import pad_offset, thimble_frames

if TYPE_CHECKING:
    from pi_thimble.protocol import State

log = logging.getLogger(LOGGER)

__all__ = ["ThimbleTick"]


class ThimbleTick(SessionState):
    """The thimble period of :class:`host.session.loop.TeleopSession`."""

    def _query_limits(self) -> Any:
        """The tightest (tilt_max, d_max) the thimbles report in their Info (else defaults)."""
        mp = _mapping()
        tilt, dmax = mp.ThimbleLimits().tilt_max, mp.ThimbleLimits().d_max
        for name, client in self._thimble_items:
            try:
                info = client.info(0.5)
            except Exception as exc:  # noqa: BLE001 - a missing answer is not fatal
                log.warning("thimble %s: no Info (%s): default limits", name, exc)
                info = None
            if info is not None:
                tilt = min(tilt, float(info.limits.tilt_max))
                dmax = min(dmax, float(info.limits.d_max))
        return mp.ThimbleLimits(tilt_max=tilt, d_max=dmax)

    def _thimbles_at_rest(self) -> None:
        """No operator sample yet (the thimbles are not assigned to fingertips): keep the
        devices alive at rest."""
        for _name, client in self._thimble_items:
            try:
                client.command_pose((0.0, 0.0, 0.0), ttl=self.cfg.thimble_ttl_s)
            except Exception:  # noqa: BLE001
                pass

    def _thimble_tick(self, t: float) -> None:
        cfg = self.cfg
        dt = 1.0 / cfg.thimble_rate_hz
        forces = np.full(len(self.thimbles), math.nan)
        any_safe = False
        for k, th in enumerate(self.thimbles):
            st = th.client.poll()
            age = th.client.age()
            lost = age is None or age > cfg.thimble_stale_s
            self._watch_feedback(t, th, lost, age, dt)
            if st is not None and not lost:
                forces[k] = float(st.force)
                any_safe = self._take_state(t, th, st, dt) or any_safe
            if self.recorder is not None and st is not None:
                self._record_state(t, th, st, age, lost)
        if any_safe:
            self._device_safe_time += dt
        if (self.thimbles and np.any(np.isfinite(forces))
                and isinstance(self.operator, FeedbackSink)):
            self.operator.feedback(forces, t=t if self._stepped else None)
        self._fb_forces = {th.name: float(forces[k]) for k, th in enumerate(self.thimbles)}
        self._send_thimble_commands(t)

    def _watch_feedback(self, t: float, th: TrackedThimble, lost: bool, age: float | None,
                        dt: float) -> None:
        """The thimble's feedback watchdog: lost and back (events, warnings), its lost time."""
        if lost and not th.lost and th.ever:
            th.lost_events += 1
            log.warning("thimble %s (id %d): feedback lost (no state for %.3f s); control "
                        "continues", th.name, th.client.device_id,
                        math.inf if age is None else age)
            self._event(t, "feedback_lost", thimble=th.name)
        elif not lost and th.lost:
            if th.ever:
                log.warning("thimble %s: feedback back", th.name)
                self._event(t, "feedback_back", thimble=th.name)
                th.back_at = t
            th.ever = True
        th.lost = lost
        if lost and not th.ever and not th.never_warned and t >= 1.0:
            th.never_warned = True
            log.warning("thimble %s (id %d): no state received yet; control continues "
                        "without its feedback", th.name, th.client.device_id)
            self._event(t, "feedback_lost", thimble=th.name)
        if lost and th.ever:
            th.lost_time += dt

    def _take_state(self, t: float, th: TrackedThimble, st: State, dt: float) -> bool:
        """A fresh State: the thimble's force, renderable maximum and figures while the team
        holds the object. Returns True when the thimble is SAFE or FAULT while holding. The
        maximum is taken when ACTIVE, and not for ``rejoin_hold_s`` after the feedback came
        back while an earlier one is known (a restarted device re-learns its finger)."""
        th.last_force = float(st.force)
        rejoining = th.force_max is not None and t - th.back_at < self.cfg.rejoin_hold_s
        if int(st.mode) == 1 and not rejoining:
            th.force_max = float(st.force_max)
        self._n_states += 1
        if not self.engaged:
            return False
        self._grasp_time_th += dt / max(1, len(self.thimbles))
        if int(st.mode) in (2, 3):  # SAFE, FAULT
            th.safe_time += dt
            return True
        if math.isfinite(th.asked):
            th.felt_err_max = max(th.felt_err_max, abs(float(st.force) - th.asked))
        return False

    def _record_state(self, t: float, th: TrackedThimble, st: State, age: float | None,
                      lost: bool) -> None:
        self.recorder.write(f"/thimble/{th.name}/state", t, {
            "t": t, "device_id": st.device_id, "seq": st.seq, "t_device": st.t_device,
            "force": st.force, "adc_raw": st.adc_raw, "alpha": st.alpha,
            "beta": st.beta, "d": st.d, "pulses_us": list(st.pulses_us),
            "mode": st.mode.name, "reason": st.reason.name,  # names, for viewers
            "rejected": list(st.rejected), "watchdog_trips": st.watchdog_trips,
            "overruns": st.overruns, "flags": int(st.flags),
            "force_target": st.force_target, "force_max": st.force_max,
            "age": math.nan if age is None else age, "feedback_lost": lost})

    def _send_thimble_commands(self, t: float) -> None:
        """Backward mapping (31)–(32) of the measured wrenches → (α, β, d) per thimble."""
        cfg = self.cfg
        sample = self.prev_sample if self.prev_sample is not None else self._cur_sample
        if sample is not None and sample.valid:
            self._last_tips = sample.fingertips
        tips = self._last_tips
        if not self.thimbles or self._out is None or tips is None:
            for th in self.thimbles:  # nothing to render yet: keep the devices ACTIVE at rest
                self._send(t, th, (0.0, 0.0, 0.0), np.zeros(3),
                           force=0.0 if cfg.rendering == "force" else None)
            return
        mp = _mapping()
        sigma = self._sigma_lf if math.isfinite(self._sigma_lf) else None
        bw = mp.backward_mapping(self._out.h_c_m, self._out.h_r_m, self.n_out, tips, s_h=1.0,
                                 include_external=cfg.render_external, sigma=sigma)
        self._sigma = float(bw.sigma)
        R = thimble_frames(tips)  # (M, 3, 3)
        f_t = np.einsum("mji,mj->mi", R, bw.forces)  # ᵗf per fingertip [N, robot scale]
        any_sat = False
        for th in self.thimbles:
            ft = f_t[th.finger]
            if cfg.rendering == "force":
                sat = self._render_force(t, th, ft)
            else:
                sat = self._render_pose(t, th, ft)
            any_sat = any_sat or sat
        self._watch_saturation(t, any_sat)

    def _render_force(self, t: float, th: TrackedThimble, ft: np.ndarray) -> bool:
        """A FORCE command for fingertip force ᵗf ``ft``; True when it was clipped."""
        cfg = self.cfg
        rf = _rendering().force_command(ft, cfg.s_h, self.thimble_limits, th.force_max)
        th.asked = rf.asked_n
        self._send(t, th, (rf.alpha, rf.beta, 0.0), ft, clipped=rf.saturated,
                   force=rf.target_n, asked=rf.asked_n)
        return rf.saturated and rf.asked_n > 0.0

    def _render_pose(self, t: float, th: TrackedThimble, ft: np.ndarray) -> bool:
        """The open-loop pose of the thimble mapping (with the pad contact offset) for ``ft``;
        True when d was clipped high."""
        cfg = self.cfg
        pose = _mapping().thimble_mapping(ft, cfg.s_h, cfg.k_t, self.thimble_limits)
        d = pose.d
        if d > 0:
            d = min(self.thimble_limits.d_max,
                    d + pad_offset(float(np.linalg.norm(ft)), cfg.pad_offset_m,
                                   cfg.pad_offset_ramp_n))
        th.asked = cfg.s_h * float(np.linalg.norm(ft)) if ft[2] > 0 else 0.0
        self._send(t, th, (pose.alpha, pose.beta, d), ft, clipped=pose.clipped,
                   asked=th.asked)
        return "d_high" in pose.reasons

    def _watch_saturation(self, t: float, any_sat: bool) -> None:
        """Time and events of a rendering clipped (``any_sat``) or a closing governed while the
        team holds the object."""
        governed = self._closing < 1.0
        sat = self.engaged and (any_sat or governed)
        if sat:
            self._saturated_time += 1.0 / self.cfg.thimble_rate_hz
        # events with a little hysteresis (3 ticks on, 10 off): no flapping at the edge
        self._sat_run = self._sat_run + 1 if sat else min(0, self._sat_run) - 1
        if not self._saturated_now and self._sat_run >= 3:
            self._saturated_now = True
            self._event(t, "rendering_saturated", sigma=self._sigma,
                        sigma_max=self._sigma_max())
        elif self._saturated_now and self._sat_run <= -10:
            self._saturated_now = False
            self._event(t, "rendering_within_range", sigma=self._sigma)

    def _send(self, t: float, th: TrackedThimble, pose: Sequence[float], f_t: np.ndarray,
              clipped: bool = False, force: float | None = None,
              asked: float = math.nan) -> None:
        ttl = self.cfg.thimble_ttl_s
        client = th.client
        if force is None:
            p3 = (float(pose[0]), float(pose[1]), float(pose[2]))

            def send() -> Any:
                return client.command_pose(p3, ttl=ttl)
        else:
            a, b, f = float(pose[0]), float(pose[1]), float(force)

            def send() -> Any:
                return client.command_force(a, b, f, ttl=ttl)
        try:
            keeper = self._keeper
            if keeper is None:
                cmd = send()
            else:
                with keeper.lock:
                    cmd = send()
                    keeper.sent(th.name, send)
        except Exception as exc:  # noqa: BLE001 - one bad command must not stop control
            log.warning("thimble %s: command %s not sent: %s", th.name, pose, exc)
            return
        self._n_cmd_sent += 1
        if self.recorder is not None:
            self.recorder.write(f"/thimble/{th.name}/command", t, {
                "t": t, "device_id": cmd.device_id, "seq": cmd.seq, "t_host": cmd.t_host,
                "alpha": cmd.alpha, "beta": cmd.beta, "d": cmd.d, "ttl": cmd.ttl,
                "mode": cmd.mode.name, "f_t": f_t, "clipped": clipped,
                "force_target": cmd.force_target, "force_asked": asked,
                "sigma": self._sigma, "closing_scale": self._closing})
