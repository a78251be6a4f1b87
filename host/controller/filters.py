"""Low-pass filters of the session, pure numerics: a digital Butterworth as second-order
sections (the operator's tremor is 8–12 Hz, so the fingertip velocities are low-passed at
2 Hz), and a first-order hold. (The load feed-forward's low-pass and fade are
``host.controller.grasp.LoadCompensation``.)"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["butter_sos", "sos_step", "Butterworth", "first_order_hold"]


def butter_sos(order: int, cutoff_hz: float, fs_hz: float) -> np.ndarray:
    """Digital Butterworth low-pass as second-order sections (bilinear, pre-warped).

    Returns sos # (⌈order/2⌉, 6) rows [b0, b1, b2, 1, a1, a2] with unit DC gain.
    Raises ValueError unless 0 < cutoff < fs/2.
    """
    if not 0 < cutoff_hz < fs_hz / 2:
        raise ValueError(f"cutoff {cutoff_hz!r} Hz; allowed: 0 < cutoff < fs/2 = {fs_hz / 2} Hz")
    k = math.tan(math.pi * cutoff_hz / fs_hz)  # pre-warped analogue cutoff (ω_a T / 2)
    sections = []
    n_pairs = order // 2
    for m in range(n_pairs):
        theta = math.pi * (2 * m + 1) / (2 * order)
        q2 = 2.0 * math.sin(theta)  # s² + q2 s + 1 (normalised pole pair)
        a0 = 1.0 + q2 * k + k * k
        b = np.array([k * k, 2 * k * k, k * k]) / a0
        a = np.array([1.0, 2.0 * (k * k - 1.0) / a0, (1.0 - q2 * k + k * k) / a0])
        sections.append(np.concatenate([b, a]))
    if order % 2:
        a0 = 1.0 + k
        sections.append(np.array([k / a0, k / a0, 0.0, 1.0, (k - 1.0) / a0, 0.0]))
    return np.array(sections)


def sos_step(sos: np.ndarray, z: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sample through cascaded sections (transposed direct form II), on any shape.

    sos # (S, 6); z # (S, 2, *x.shape) state; x the input sample. Returns (y, new z).
    """
    z = z.copy()
    y = np.asarray(x, dtype=float)
    for s in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = sos[s]
        out = b0 * y + z[s, 0]
        z[s, 0] = b1 * y - a1 * out + z[s, 1]
        z[s, 1] = b2 * y - a2 * out
        y = out
    return y, z


class Butterworth:
    """A stateful low-pass for arrays of a fixed shape (wraps :func:`sos_step`)."""

    def __init__(self, order: int, cutoff_hz: float, fs_hz: float, shape: tuple[int, ...]):
        self.sos = butter_sos(order, cutoff_hz, fs_hz)
        self.shape = shape
        self.z = np.zeros((self.sos.shape[0], 2) + shape)

    def reset(self) -> None:
        self.z[:] = 0.0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y, self.z = sos_step(self.sos, self.z, x)
        return y

def first_order_hold(v: np.ndarray, a: np.ndarray, dt_since: float, horizon: float) -> np.ndarray:
    """v + a·τ with τ = clip(dt_since, 0, horizon): the commanded velocity between samples."""
    return v + a * min(max(dt_since, 0.0), horizon)
