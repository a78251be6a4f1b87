"""The session's operator tick (100 Hz): read the operator source, run its watchdog, estimate
the fingertip velocities (finite differences, Butterworth low-pass) and the hand's rotation,
the forward mapping (26)–(30) → v_c^d, v̇_c^d, v_r^d, and the closing command kept inside what
the thimbles can render. The module doc of :mod:`host.session.loop` describes the
whole loop."""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from host.controller import quaternion as quat
from host.controller.filters import Butterworth
from host.controller.grasp import as_pure_squeeze
from host.operators.base import OperatorSample, SteppedSource
from host.session.state import LOGGER, SessionState, _mapping, _rendering
from host.session.steps import finger_velocities, operator_status

if TYPE_CHECKING:
    from host.controller.mappings import ForwardCommand

log = logging.getLogger(LOGGER)

__all__ = ["OperatorTick"]


class OperatorTick(SessionState):
    """The operator period of :class:`host.session.loop.TeleopSession`."""

    def _operator_tick(self, t: float) -> None:
        cfg = self.cfg
        sample, now = self._read_operator(t)
        self._cur_sample = sample
        was_frozen = self.watch.frozen
        self.watch, fresh = operator_status(self.watch, sample, now, cfg.operator_timeout_s,
                                            1.0 / cfg.operator_rate_hz)
        if sample is not None and not self.thimbles and self._thimble_items:
            self._assign_thimbles(sample)
        if sample is not None and sample.phase:
            self._phase = sample.phase
        new_sample = sample is not None and (self.prev_sample is None
                                             or sample.seq != self.prev_sample.seq
                                             or sample.t != self.prev_sample.t)
        if self.recorder is not None and sample is not None and new_sample:
            self.recorder.write("/operator", t, sample)
        if not fresh:
            self._freeze(t, was_frozen)
            return
        if was_frozen:
            self.integ.resume()
            if self.watch.freezes:
                log.warning("operator input back at t = %.3f s: reference follows again", t)
                self._event(t, "operator_resumed")
        if not new_sample:
            self._record_command(t, frozen=False)
            return
        assert sample is not None  # a new sample is never None
        v_tips = finger_velocities(self.prev_sample, sample)
        self.prev_sample = sample
        if v_tips is None:
            return
        self._forward(t, sample, v_tips)
        self._record_command(t, frozen=False)

    def _read_operator(self, t: float) -> tuple[OperatorSample | None, float]:
        """The operator's latest sample and the time to watch it on: a stepped source on the
        session clock, any other on ``time.monotonic()``."""
        op = self.operator
        if self._stepped:  # the value step() returns: latest() may read another clock
            assert isinstance(op, SteppedSource)
            return op.step(t), t
        now = time.monotonic()
        return op.latest(), now

    def _freeze(self, t: float, was_frozen: bool) -> None:
        """Operator input stale or untracked: the object reference frozen (the grasp kept), the
        velocity estimate restarted, zero commands."""
        if not was_frozen:
            log.warning("operator input stale or untracked at t = %.3f s: object reference "
                        "frozen, grasp kept", t)
            self._event(t, "operator_frozen")
        self.integ.freeze()
        self.prev_sample = None
        self._reset_filters()
        self.v_c_cmd = np.zeros(6)
        self.a_c_cmd = np.zeros(6)
        self.v_r_cmd = np.zeros((self.n - 1, 6))
        self._record_command(t, frozen=True)

    def _reset_filters(self) -> None:
        self._prev_hand = None
        if self._lp_w is not None:
            self._lp_w.reset()
        if self._lp_c is not None:
            self._lp_c.reset()
        if self._lp_r is not None:
            self._lp_r.reset()
        self._v_c_f_prev = None

    def _forward(self, t: float, sample: OperatorSample, v_tips: np.ndarray) -> None:
        """Filter the fingertip velocities and run the forward mapping (26)–(30)."""
        cfg = self.cfg
        mp = _mapping()
        if self._lp_c is None:
            self._lp_c = Butterworth(cfg.velocity_order, cfg.velocity_cutoff_hz, self._fs,
                                     v_tips.shape)
            self._lp_r = Butterworth(cfg.relative_order, cfg.relative_cutoff_hz, self._fs,
                                     v_tips.shape)
        assert self._lp_r is not None
        v_c_tips = self._lp_c(v_tips)
        v_r_tips = self._lp_r(v_tips)
        tips = sample.fingertips
        omega = self._hand_omega(sample)
        fc = mp.forward_mapping(tips, v_c_tips, self.p_latch, r_o=self.r_o, hand_omega=omega)
        fr = mp.forward_mapping(tips, v_r_tips, self.p_latch, r_o=self.r_o)
        if self.s_d is None:
            self.s_d = float(fr.s_d)
            log.info("s_d = r_o / r_vo = %.4f / %.4f = %.3f (held)", self.r_o, fr.r_vo, self.s_d)
        v_c_d = np.array(fc.v_c_d, dtype=float).reshape(6)
        if not self.engaged:
            v_c_d = np.zeros(6)
        a = np.zeros(6) if self._v_c_f_prev is None else (v_c_d - self._v_c_f_prev) * self._fs
        self._v_c_f_prev = v_c_d
        self.v_c_cmd, self.a_c_cmd = v_c_d, a
        # (30) with s_d held at its initial value (the mapping's s_d follows r_vo)
        self.v_r_cmd = np.asarray(fr.v_r_d, dtype=float).reshape(self.n - 1, 6) * (
            self.s_d / fr.s_d)
        self._govern_squeeze(fr)
        # on the object: the closing as a pure squeeze (host.controller.grasp.as_pure_squeeze)
        sq = self._sig_f if math.isfinite(self._sig_f) else 0.0
        self.v_r_cmd = as_pure_squeeze(self.v_r_cmd, fr.normals, -self.normals,
                                       sq / cfg.squeeze_shape_n)
        self.t_cmd = t

    def _govern_squeeze(self, fr: ForwardCommand) -> None:
        """The squeeze kept inside what the thimbles can render (rendering module doc): the
        closing command scaled down near σ_max, and opened a little beyond it. Judged on σ
        low-passed at 2 Hz and its rate at 1 Hz (the pads chatter at tens of Hz), the closing
        scale moving by at most 0.1 per tick (no on/off at the operator rate). ``fr``: the
        relative forward mapping of this tick."""
        cfg = self.cfg
        assert self.s_d is not None  # held by _forward before
        sig = self._sigma_lf
        if math.isfinite(sig):
            a2 = 1.0 - math.exp(-2.0 * math.pi * 2.0 / self._fs)
            a1 = 1.0 - math.exp(-2.0 * math.pi * 1.0 / self._fs)
            prev = self._sig_f
            self._sig_f = sig if not math.isfinite(prev) else prev + a2 * (sig - prev)
            if math.isfinite(prev):
                self._sig_rate += a1 * ((self._sig_f - prev) * self._fs - self._sig_rate)
        sig_f = self._sig_f
        smax = self._sigma_max()
        if fr.dr_vo < 0.0:  # closing: scaled down as the predicted squeeze nears σ_max
            pred = sig_f + max(0.0, self._sig_rate) * cfg.closing_lead_s
            target = _rendering().closing_scale(pred, smax, cfg.closing_band)
        else:
            target = 1.0
        self._closing = min(max(target, self._closing - 0.1), self._closing + 0.1)
        if fr.dr_vo < 0.0:
            self.v_r_cmd = self.v_r_cmd * self._closing
        if math.isfinite(smax) and math.isfinite(sig_f) and sig_f > smax and fr.dr_vo <= 0.0:
            # beyond σ_max (the squeeze lags the reference): open a little, whatever is asked
            nh = np.asarray(fr.normals, dtype=float)
            back = cfg.squeeze_backoff * (sig_f - smax) * self.s_d
            self.v_r_cmd = np.zeros((self.n - 1, 6))
            self.v_r_cmd[:, :3] = back * (nh[:-1] - nh[1:])

    def _hand_omega(self, sample: OperatorSample) -> np.ndarray | None:
        """ω of the tracked hand frame [rad/s, world] (low-passed), None without one."""
        hp = sample.hand_pose
        if hp is None:
            self._prev_hand = None
            return None
        q = quat.normalize(np.asarray(hp.quat, dtype=float))
        prev, self._prev_hand = self._prev_hand, (sample.t, q)
        if self._lp_w is None:
            self._lp_w = Butterworth(self.cfg.velocity_order, self.cfg.velocity_cutoff_hz,
                                     self._fs, (3,))
        if prev is None or not sample.t > prev[0]:
            return self._lp_w(np.zeros(3))
        dq = quat.mul(q, quat.conj(prev[1]))
        if dq[0] < 0.0:  # q and −q are one rotation: the short way round
            dq = -dq
        w = quat.to_rotvec(dq)
        return self._lp_w(np.asarray(w, dtype=float) / (sample.t - prev[0]))

    def _record_command(self, t: float, frozen: bool) -> None:
        if self.recorder is None:
            return
        self.recorder.write("/subtask/command", t, {
            "t": t, "v_c_d": self.v_c_cmd, "dv_c_d": self.a_c_cmd, "v_r_d": self.v_r_cmd,
            "frozen": frozen, "engaged": self.engaged, "phase": self._phase,
            "s_d": self.s_d if self.s_d is not None else math.nan})
