"""The pure per-tick work of the teleoperation session: fingertip velocities, the clutch's
hysteresis, pad squeezes, thimble frames, the pad contact offset and the operator watchdog.
Each is a function of its inputs (tested in tests/controller/test_session_units.py);
:class:`host.session.loop.TeleopSession` is the loop around them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.operators.base import OperatorSample, is_stale
from host.session.histogram import DurationHistogram

__all__ = ["finger_velocities", "engage_update", "squeeze_forces", "thimble_frames",
           "pad_offset", "OperatorWatch", "operator_status", "pace", "busy_figures"]


def pace(lag_s: float, jitter_s: float) -> tuple[float, float]:
    """The pacing decision at an operator tick for a lag ``lag_s`` of session time behind the
    wall clock (negative: ahead): (sleep [s], stall [s]). Ahead: sleep the difference. Behind by
    up to ``jitter_s``: neither (the next periods make it up). Behind by more: a stall of the
    whole lag, which the caller does not make up (it moves its pacing origin by it)."""
    if lag_s < 0:
        return -lag_s, 0.0
    return 0.0, (lag_s if lag_s > jitter_s else 0.0)


def busy_figures(busy: DurationHistogram, period_s: float) -> dict[str, float]:
    """How much of each pacing period the loop worked: p50 / p99 [ms] (to the histogram's
    1 %), the exact max [ms] and the mean share of the period (``duty``; above 1 the loop
    cannot keep real time on this machine)."""
    if not busy.count:
        return {"p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan, "duty": math.nan,
                "periods": 0, "period_ms": 1e3 * period_s}
    return {"p50_ms": round(1e3 * busy.percentile(50), 3),
            "p99_ms": round(1e3 * busy.percentile(99), 3),
            "max_ms": round(1e3 * busy.max, 3),
            "duty": round(busy.mean() / period_s, 3), "periods": busy.count,
            "period_ms": round(1e3 * period_s, 3)}


def finger_velocities(prev: OperatorSample | None, cur: OperatorSample) -> np.ndarray | None:
    """Fingertip velocities (M, 3) [m/s] by finite difference of two consecutive valid samples;
    None if there is no previous sample, either is untracked, or time did not advance."""
    if prev is None or not prev.valid or not cur.valid or prev.m != cur.m:
        return None
    dt = cur.t - prev.t
    if not dt > 0:
        return None
    return (cur.fingertips - prev.fingertips) / dt


def engage_update(engaged: bool, below_s: float, squeeze_n: float, dt: float, on_n: float,
                  off_n: float, hold_s: float) -> tuple[bool, float]:
    """Hysteresis of the cooperative clutch, one step of ``dt`` [s].

    Engage when the squeeze exceeds ``on_n``; release once it has stayed below ``off_n`` for
    ``hold_s`` (a short dip while the grip settles does not drop the cooperative motion).
    Returns (engaged, time spent below off_n [s]).
    """
    if not math.isfinite(squeeze_n):
        return engaged, below_s
    if not engaged:
        return (squeeze_n > on_n), 0.0
    if squeeze_n >= off_n:
        return True, 0.0
    below_s += dt
    return (below_s < hold_s), below_s


def squeeze_forces(h_m: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Each pad's squeeze [N] (N,): the measured force ON the pad against its inward normal,
    f_i = −h_m,i[:3] · n̂_i (positive while the pad presses the object)."""
    return -np.einsum("ij,ij->i", h_m[:, :3], normals)




def thimble_frames(fingertips: np.ndarray) -> np.ndarray:
    """Rotation matrices (M, 3, 3) of each thimble frame {t_i} in {w}.

    z_i points from the virtual object's centre (the fingertips' centroid) out through
    fingertip i — the direction in which the object pushes the finger in a squeeze, so that
    ᵗf_z > 0 and (α, β) = (0, 0) for a pure squeeze; x_i is horizontal, y_i = z_i × x_i.
    """
    tips = np.asarray(fingertips, dtype=float)
    z = tips - tips.mean(axis=0)  # (M, 3)
    nz = np.sqrt(np.einsum("ij,ij->i", z, z))
    far = nz > 1e-9
    z = np.where(far[:, None], z / np.where(far, nz, 1.0)[:, None], [0.0, 0.0, 1.0])
    x = np.stack([-z[:, 1], z[:, 0], np.zeros(len(z))], axis=1)  # e_z × z
    nx = np.sqrt(np.einsum("ij,ij->i", x, x))
    side = nx >= 1e-9
    x = np.where(side[:, None], x / np.where(side, nx, 1.0)[:, None], [1.0, 0.0, 0.0])
    y = np.stack([z[:, 1] * x[:, 2] - z[:, 2] * x[:, 1], z[:, 2] * x[:, 0] - z[:, 0] * x[:, 2],
                  z[:, 0] * x[:, 1] - z[:, 1] * x[:, 0]], axis=1)  # z × x
    return np.stack([x, y, z], axis=2)  # columns x, y, z






def pad_offset(force_n: float, offset_m: float, ramp_n: float) -> float:
    """Extra platform travel [m] to reach the pad, ramped in over ``ramp_n`` of rendered force."""
    if not force_n > 0:
        return 0.0
    return offset_m * min(1.0, force_n / ramp_n)


@dataclass
class OperatorWatch:
    """Operator watchdog state: frozen, counts of freezes, frozen time, last fresh sample."""

    frozen: bool = True  # until the first fresh, tracked sample
    freezes: int = 0
    frozen_time: float = 0.0
    last_seq: int | None = None


def operator_status(watch: OperatorWatch, sample: OperatorSample | None, now: float,
                    timeout: float, dt: float) -> tuple[OperatorWatch, bool]:
    """Advance the watchdog by one operator period ``dt`` [s] at ``now`` (the source's clock).

    Returns (new watch, fresh) where fresh says the sample is usable (not stale, all tracked).
    A transition fresh → not fresh counts one freeze.
    """
    bad = is_stale(sample, now, timeout) or not sample.valid  # type: ignore[union-attr]
    w = OperatorWatch(watch.frozen, watch.freezes, watch.frozen_time, watch.last_seq)
    if bad:
        if not w.frozen:
            w.freezes += 1
        w.frozen = True
        w.frozen_time += dt
    else:
        w.frozen = False
        w.last_seq = sample.seq  # type: ignore[union-attr]
    return w, not bad
