"""The session's operator period (100 Hz): read the operator source, run its watchdog, estimate
the fingertip velocities (finite differences, Butterworth low-pass) and the hand's rotation,
the forward mapping (26)–(30) → v_c^d, v̇_c^d, v_r^d, and the closing command kept inside what
the thimbles can render.

In (:class:`OperatorInputs`): the clutch, the load-free σ and σ_max. Out
(:class:`OperatorReport`): the new :class:`~host.session.control_part.SubtaskCommand` if any,
whether the reference is to be frozen or resumed, the sample (new or not) and the figures the
recording takes. The session's module doc (``host.session.loop``) describes the whole loop.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from host.controller import quaternion as quat
from host.controller.filters import Butterworth
from host.controller.grasp import as_pure_squeeze
from host.controller.mappings import ForwardCommand, forward_mapping, min_enclosing_sphere
from host.controller.rendering import closing_scale
from host.operators.base import OperatorSample, OperatorSource, SteppedSource
from host.session.config import SessionConfig
from host.session.control_part import SubtaskCommand
from host.session.events import EventLog
from host.session.latch import GraspLatch
from host.session.steps import OperatorWatch, finger_velocities, operator_status

log = logging.getLogger(__name__)

__all__ = ["OperatorInputs", "OperatorReport", "OperatorPart"]


@dataclass(frozen=True)
class OperatorInputs:
    """What the operator period reads from the others."""

    engaged: bool  # the clutch (control)
    sigma_lf: float  # load-free σ at the robots [N] (control; NaN before the first period)
    sigma_max: float  # the squeeze the thimbles can still render [N] (thimbles)


@dataclass(frozen=True)
class OperatorReport:
    """What one operator period did."""

    sample: OperatorSample | None  # the source's latest sample (None: nothing yet)
    new_sample: bool  # ``sample`` is one not seen before (it is recorded)
    fresh: bool  # the sample is usable (not stale, every fingertip tracked)
    command: SubtaskCommand | None  # a new command (None: the previous one holds)
    freeze: bool  # the reference is to be frozen (operator stale)
    resume: bool  # ... resumed (fresh input back)
    record_command: bool  # the period's command is recorded (/subtask/command)


class OperatorPart:
    """The operator period of a session: ``source`` read at ``cfg.operator_rate_hz``."""

    def __init__(self, source: OperatorSource, cfg: SessionConfig, latch: GraspLatch,
                 events: EventLog) -> None:
        self.source = source
        self.cfg = cfg
        self.latch = latch
        self.n = latch.n_robots
        self._events = events
        self.stepped = isinstance(source, SteppedSource)
        self.fs = cfg.operator_rate_hz
        self.watch = OperatorWatch()
        self.prev_sample: OperatorSample | None = None
        self.sample: OperatorSample | None = None  # the latest read
        self.phase = ""
        self.s_d: float | None = cfg.s_d
        self.closing = 1.0  # current scale of the closing command
        self.command = SubtaskCommand.rest(self.n)  # the last command given
        self._sig_f = math.nan  # σ low-passed at the operator rate [N]
        self._sig_rate = 0.0  # dσ/dt, low-passed [N/s]
        self._lp_c: Butterworth | None = None
        self._lp_r: Butterworth | None = None
        self._lp_w: Butterworth | None = None
        self._prev_hand: tuple[float, np.ndarray] | None = None
        self._v_c_f_prev: np.ndarray | None = None
        self.mapping_s = 0.0  #: wall time spent in the forward mapping so far [s]

    # -- the period
    def tick(self, t: float, inp: OperatorInputs) -> OperatorReport:
        cfg = self.cfg
        sample, now = self._read(t)
        self.sample = sample
        was_frozen = self.watch.frozen
        self.watch, fresh = operator_status(self.watch, sample, now, cfg.operator_timeout_s,
                                            1.0 / cfg.operator_rate_hz)
        if sample is not None and sample.phase:
            self.phase = sample.phase
        new_sample = sample is not None and (self.prev_sample is None
                                             or sample.seq != self.prev_sample.seq
                                             or sample.t != self.prev_sample.t)
        if not fresh:
            self._freeze(t, was_frozen)
            return OperatorReport(sample, new_sample, False, self.command, freeze=True,
                                  resume=False, record_command=True)
        resume = was_frozen
        if was_frozen and self.watch.freezes:
            log.warning("operator input back at t = %.3f s: reference follows again", t)
            self._events(t, "operator_resumed")
        if not new_sample:
            return OperatorReport(sample, False, True, None, freeze=False, resume=resume,
                                  record_command=True)
        assert sample is not None  # a new sample is never None
        v_tips = finger_velocities(self.prev_sample, sample)
        self.prev_sample = sample
        if v_tips is None:
            return OperatorReport(sample, True, True, None, freeze=False, resume=resume,
                                  record_command=False)
        t0 = time.perf_counter()
        self.command = self.forward(t, sample, v_tips, inp)
        self.mapping_s += time.perf_counter() - t0
        return OperatorReport(sample, True, True, self.command, freeze=False, resume=resume,
                              record_command=True)

    def _read(self, t: float) -> tuple[OperatorSample | None, float]:
        """The source's latest sample and the time to watch it on: a stepped source on the
        session clock, any other on ``time.monotonic()``."""
        src = self.source
        if self.stepped:  # the value step() returns: latest() may read another clock
            assert isinstance(src, SteppedSource)
            return src.step(t), t
        return src.latest(), time.monotonic()

    def _freeze(self, t: float, was_frozen: bool) -> None:
        """Operator input stale or untracked: zero commands, the velocity estimate restarted
        (the caller freezes the reference: the grasp is kept)."""
        if not was_frozen:
            log.warning("operator input stale or untracked at t = %.3f s: object reference "
                        "frozen, grasp kept", t)
            self._events(t, "operator_frozen")
        self.prev_sample = None
        self._reset_filters()
        self.command = SubtaskCommand.rest(self.n, self.command.t)

    def _reset_filters(self) -> None:
        self._prev_hand = None
        for lp in (self._lp_w, self._lp_c, self._lp_r):
            if lp is not None:
                lp.reset()
        self._v_c_f_prev = None

    # -- the forward mapping
    def forward(self, t: float, sample: OperatorSample, v_tips: np.ndarray,
                inp: OperatorInputs) -> SubtaskCommand:
        """Filter the fingertip velocities ``v_tips`` (M, 3) [m/s] and run the forward mapping
        (26)–(30): the command of this period."""
        cfg, latch = self.cfg, self.latch
        if self._lp_c is None or self._lp_r is None:
            self._lp_c = Butterworth(cfg.velocity_order, cfg.velocity_cutoff_hz, self.fs,
                                     v_tips.shape)
            self._lp_r = Butterworth(cfg.relative_order, cfg.relative_cutoff_hz, self.fs,
                                     v_tips.shape)
        v_c_tips = self._lp_c(v_tips)
        v_r_tips = self._lp_r(v_tips)
        tips = sample.fingertips
        omega = self._hand_omega(sample)
        vo = min_enclosing_sphere(tips)  # one virtual object for both mappings
        fc = forward_mapping(tips, v_c_tips, latch.p_latch, r_o=latch.r_o, hand_omega=omega,
                             vo=vo)
        fr = forward_mapping(tips, v_r_tips, latch.p_latch, r_o=latch.r_o, vo=vo)
        if self.s_d is None:
            self.s_d = float(fr.s_d)
            log.info("s_d = r_o / r_vo = %.4f / %.4f = %.3f (held)", latch.r_o, fr.r_vo,
                     self.s_d)
        v_c_d = np.array(fc.v_c_d, dtype=float).reshape(6)
        if not inp.engaged:
            v_c_d = np.zeros(6)
        a = np.zeros(6) if self._v_c_f_prev is None else (v_c_d - self._v_c_f_prev) * self.fs
        self._v_c_f_prev = v_c_d
        # (30) with s_d held at its initial value (the mapping's s_d follows r_vo)
        v_r = np.asarray(fr.v_r_d, dtype=float).reshape(self.n - 1, 6) * (self.s_d / fr.s_d)
        v_r = self._govern_squeeze(fr, v_r, inp)
        # on the object: the closing as a pure squeeze (host.controller.grasp.as_pure_squeeze)
        sq = self._sig_f if math.isfinite(self._sig_f) else 0.0
        v_r = as_pure_squeeze(v_r, fr.normals, -latch.normals, sq / cfg.squeeze_shape_n)
        return SubtaskCommand(v_c=v_c_d, a_c=a, v_r=v_r, t=t)

    def _govern_squeeze(self, fr: ForwardCommand, v_r: np.ndarray,
                        inp: OperatorInputs) -> np.ndarray:
        """The squeeze kept inside what the thimbles can render (rendering module doc): the
        closing command scaled down near σ_max, and opened a little beyond it. Judged on σ
        low-passed at 2 Hz and its rate at 1 Hz (the pads chatter at tens of Hz), the closing
        scale moving by at most 0.1 per tick (no on/off at the operator rate). ``fr``: the
        relative forward mapping of this tick; returns the governed v_r^d (N − 1, 6)."""
        cfg = self.cfg
        assert self.s_d is not None  # held by forward before
        sig = inp.sigma_lf
        if math.isfinite(sig):
            a2 = 1.0 - math.exp(-2.0 * math.pi * 2.0 / self.fs)
            a1 = 1.0 - math.exp(-2.0 * math.pi * 1.0 / self.fs)
            prev = self._sig_f
            self._sig_f = sig if not math.isfinite(prev) else prev + a2 * (sig - prev)
            if math.isfinite(prev):
                self._sig_rate += a1 * ((self._sig_f - prev) * self.fs - self._sig_rate)
        sig_f = self._sig_f
        smax = inp.sigma_max
        if fr.dr_vo < 0.0:  # closing: scaled down as the predicted squeeze nears σ_max
            pred = sig_f + max(0.0, self._sig_rate) * cfg.closing_lead_s
            target = closing_scale(pred, smax, cfg.closing_band)
        else:
            target = 1.0
        self.closing = min(max(target, self.closing - 0.1), self.closing + 0.1)
        if fr.dr_vo < 0.0:
            v_r = v_r * self.closing
        if math.isfinite(smax) and math.isfinite(sig_f) and sig_f > smax and fr.dr_vo <= 0.0:
            # beyond σ_max (the squeeze lags the reference): open a little, whatever is asked
            nh = np.asarray(fr.normals, dtype=float)
            back = cfg.squeeze_backoff * (sig_f - smax) * self.s_d
            v_r = np.zeros((self.n - 1, 6))
            v_r[:, :3] = back * (nh[:-1] - nh[1:])
        return v_r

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
                                     self.fs, (3,))
        if prev is None or not sample.t > prev[0]:
            return self._lp_w(np.zeros(3))
        dq = quat.mul(q, quat.conj(prev[1]))
        if dq[0] < 0.0:  # q and −q are one rotation: the short way round
            dq = -dq
        w = quat.to_rotvec(dq)
        return self._lp_w(np.asarray(w, dtype=float) / (sample.t - prev[0]))

    def tips(self) -> np.ndarray | None:
        """The fingertips of the latest valid sample (M, 3) [m] (the backward mapping's
        frame), None before the first."""
        s = self.prev_sample if self.prev_sample is not None else self.sample
        return s.fingertips if s is not None and s.valid else None
