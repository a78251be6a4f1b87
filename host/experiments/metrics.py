"""Metrics of the paper's experiments (i)–(iii): pure functions of recorded arrays.

Errors are actual − desired (the paper's sign). "mean" is the signed mean over the measured
phase (what the paper reports), "rms" the root mean square, "peak" the largest absolute value
(per axis). Velocities in m/s and rad/s, forces in N.
"""

from __future__ import annotations

import numpy as np


def signed_mean(e: np.ndarray) -> np.ndarray:
    """Signed mean over time (axis 0) of errors e (T, k) → (k,)."""
    return np.mean(e, axis=0)


def rms(e: np.ndarray) -> np.ndarray:
    """Root mean square over time (axis 0) (T, k) → (k,)."""
    return np.sqrt(np.mean(np.square(e), axis=0))


def peak(e: np.ndarray) -> np.ndarray:
    """Largest absolute value over time (axis 0) (T, k) → (k,)."""
    return np.max(np.abs(e), axis=0)


def signed_peak(e: np.ndarray) -> np.ndarray:
    """The value (with its sign) of largest magnitude over time (axis 0) (T, k) → (k,)."""
    idx = np.argmax(np.abs(e), axis=0)
    return e[idx, np.arange(e.shape[1])]


def window_peak(t: np.ndarray, e: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """Signed peak of e (T, k) within t0 ≤ t ≤ t1 [s] → (k,)."""
    sel = (t >= t0) & (t <= t1)
    if not np.any(sel):
        return np.zeros(e.shape[1])
    return signed_peak(e[sel])


def long_runs(mask: np.ndarray, min_len: int) -> np.ndarray:
    """The samples of ``mask`` (T,) or (T, N) that lie in a run of at least ``min_len``
    consecutive True samples (per column): same shape, bool."""
    m = np.asarray(mask, dtype=bool)
    flat = m.reshape(m.shape[0], -1)
    out = np.zeros_like(flat)
    for j in range(flat.shape[1]):
        for a, b in runs(flat[:, j]):
            if b - a >= min_len:
                out[a:b, j] = True
    return out.reshape(m.shape)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The runs of consecutive True samples of a (T,) mask as [start, end) index pairs."""
    col = np.asarray(mask, dtype=np.int8).reshape(-1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], col, [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def below_two_pads(held: np.ndarray, on_support: np.ndarray, pad_force: np.ndarray,
                   min_force: float) -> np.ndarray:
    """(T,) bool: held off its support with fewer than two pads pressing ≥ ``min_force`` [N]
    (one pad cannot hold an object by friction)."""
    return held & ~on_support & (np.count_nonzero(pad_force >= min_force, axis=1) < 2)


def slip_distance(pad_slip: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """How far each pad slid over the object on the samples of ``mask`` (T,): the path
    ∫ |v_slip| dt of the sliding speeds ``pad_slip`` (T, N) [m/s] → (N,) [m]."""
    return np.sum(np.asarray(pad_slip)[np.asarray(mask, dtype=bool)], axis=0) * dt


def dip_slip(pad_slip: np.ndarray, dips: list[tuple[int, int]], dt: float) -> tuple[float, float]:
    """The object's slip over the pads during each dip [start, end): the largest path any pad
    slid within one dip [m], and the largest sliding speed in any dip [m/s] (0, 0 without
    dips)."""
    if not dips:
        return 0.0, 0.0
    s = np.asarray(pad_slip)
    path = max(float(np.max(np.sum(s[a:b], axis=0))) * dt for a, b in dips)
    return path, max(float(np.max(s[a:b])) for a, b in dips)


def object_dropped(
    held: np.ndarray,
    obj_z: np.ndarray,
    obj_offset: np.ndarray,
    pad_force: np.ndarray,
    on_support: np.ndarray,
    dt: float,
    *,
    max_offset: float = 0.03,
    min_force: float = 0.5,
    max_loss_time: float = 0.05,
    floor_z: float = 0.2,
    pad_slip: np.ndarray | None = None,
    max_slip: float = np.inf,
) -> bool:
    """Whether the team lost the object.

    Args:
        held: (T,) bool, True where the team is meant to hold the object.
        obj_z: (T,) object centre height [m].
        obj_offset: (T,) distance [m] between the object's centre and where the grasp put it
            (its centre at the grasp, moved rigidly with the pads' centroid).
        pad_force: (T, N) normal force of each pad on the object [N].
        on_support: (T,) bool, the object touches the table or the floor.
        dt: sample period [s].

    Dropped if: the object falls below ``floor_z``; or, while held, it slips more than
    ``max_offset`` from the grasp; or, while held and off its support, fewer than two pads
    press on it (force ≥ ``min_force``) for longer than ``max_loss_time`` — one pad cannot
    hold an object by friction; or, given the pads' sliding speeds ``pad_slip`` (T, N)
    [m/s], some pad slid over the object by more than ``max_slip`` [m] while it was held
    (:func:`slip_distance`). (A single pad that loses contact while the others hold the
    object is not a drop; the experiments judge it separately, as they judge any moment
    below two pads.)
    """
    if np.any(obj_z < floor_z):
        return True
    if np.any(held & (obj_offset > max_offset)):
        return True
    if pad_slip is not None and np.any(slip_distance(pad_slip, held, dt) > max_slip):
        return True
    lost = below_two_pads(held, on_support, pad_force, min_force)
    limit = max(1, int(round(max_loss_time / dt)))
    return bool(long_runs(lost, limit + 1).any())  # longer than max_loss_time


def experiment_i(t: np.ndarray, e_v: np.ndarray, e_vr: np.ndarray, t_end: float) -> dict:
    """Metrics of experiment (i).

    Args:
        t: (T,) time since the profile started [s].
        e_v: (T, 3) cooperative linear velocity error v_c − v_c^d [m/s].
        e_vr: (T, k) relative subtask velocity error v_r − v_r^d (translational rows) [m/s].
        t_end: duration of the profile [s].
    """
    return {
        "velocity_error_mean": signed_mean(e_v).tolist(),
        "velocity_error_rms": rms(e_v).tolist(),
        "velocity_error_peak": peak(e_v).tolist(),
        "velocity_error_peak_start": window_peak(t, e_v, 0.0, 1.0).tolist(),
        "velocity_error_peak_end": window_peak(t, e_v, t_end - 1.0, t_end).tolist(),
        "relative_velocity_error_rms": float(np.sqrt(np.mean(np.sum(e_vr**2, axis=1)))),
    }


def experiment_ii(e_w: np.ndarray, e_vr: np.ndarray) -> dict:
    """Metrics of experiment (ii): e_w (T,) angular velocity error about z [rad/s]."""
    e = e_w.reshape(-1, 1)
    return {
        "angular_velocity_error_mean": float(signed_mean(e)[0]),
        "angular_velocity_error_rms": float(rms(e)[0]),
        "angular_velocity_error_peak": float(peak(e)[0]),
        "relative_velocity_error_rms": float(np.sqrt(np.mean(np.sum(e_vr**2, axis=1)))),
    }


def experiment_iii(
    e_approach: np.ndarray,
    v_d_approach: np.ndarray,
    e_impact: np.ndarray,
    e_manip: np.ndarray,
    internal_force: np.ndarray,
) -> dict:
    """Metrics of experiment (iii).

    Args:
        e_approach: (Ta, k) relative velocity error along each pair's line before contact [m/s].
        v_d_approach: (Ta, k) the desired relative velocity there (its sign is the direction).
        e_impact: (Ti, k) the same error from the first contact to the latch [m/s].
        e_manip: (Tm, k) the same error in the manipulation phase [m/s].
        internal_force: (Tm,) squeeze (mean normal force of the pads) [N].
    """
    s = np.sign(v_d_approach)
    excess = np.maximum(s * e_approach, 0.0)  # actual faster than desired, in its direction
    return {
        "approach_overshoot": float(np.max(excess)) if excess.size else 0.0,
        "approach_error_peak": float(np.max(np.abs(e_approach))) if e_approach.size else 0.0,
        "impact_error_peak": float(np.max(np.abs(e_impact))) if e_impact.size else 0.0,
        "manipulation_error_mean": float(np.mean(np.abs(e_manip))),
        "manipulation_error_rms": float(np.sqrt(np.mean(e_manip**2))),
        "manipulation_error_peak": float(np.max(np.abs(e_manip))),
        "internal_force_mean": float(np.mean(internal_force)),
    }
