"""Grasp pieces of the control layer: the pure-squeeze preload and the pad-force sensing.

Squeeze preload (used by the experiments' grasp procedure and by the teleoperation session).
With h = J_rᵀ h_r (paper eq. (14)), a relative translational wrench h_r,k = F Σ_{i≤k} n̂_i
presses every pad i with F along its inward normal n̂_i (:func:`squeeze_pattern`). J_rᵀ also
hands pad k the moment −r_k,k+1 × h_r,k (the lever S(r_k,k+1) ω_k of (14)). For N = 2 the pair
line is the squeeze direction and the moment vanishes; for N ≥ 3 the pads would receive moments
about tangent axes that a pad contact cannot hold, and they roll until the relative orientation
spring balances them (uneven squeezes). The rotational part m_k = Σ_{j≤k} r_j,j+1 × f_j
(:func:`squeeze_moments`) cancels them: pad k gets m_k − r_k,k+1 × f_k − m_k−1 = 0, the last pad
−m_N−2 = 0 because the normals meet at the centre. :func:`moment_preload` turns it into the
relative orientation set point q_r^d for which the spring of (25) produces F·m_k.

Pad-force sensing (:class:`SqueezeSensing`): what a real grasp controller does with a wrist
F/T reading before it trusts it: tare the bias while the pads are in free space (the mean over
a window), low-pass filter, and detect contact with a threshold set from the measured noise
and a hold time (hysteresis), so that 1 N of noise and a 2 N bias neither fire a contact in free
air nor hide one.
"""

from __future__ import annotations

import math

import numpy as np

from host.controller import quaternion as quat
from host.controller.errors import ControllerError


def closing_pattern(n_hat: np.ndarray) -> np.ndarray:
    """Pair directions of a pure inward motion n̂_k − n̂_{k+1}: (N, 3) → (N−1, 3)."""
    return n_hat[:-1] - n_hat[1:]


def squeeze_pattern(n_hat: np.ndarray) -> np.ndarray:
    """Pair set-point offsets per newton·(1/k_r) for a pure squeeze, Σ_{i≤k} n̂_i: (N−1, 3).

    With h = J_rᵀ h_r, pad i receives h_r,i − h_r,i−1; h_r,k = F Σ_{i≤k} n̂_i gives every pad
    the force F n̂_i.
    """
    return np.cumsum(n_hat, axis=0)[:-1]


def as_pure_squeeze(v_r: np.ndarray, n_closing: np.ndarray, n_squeeze: np.ndarray,
                    weight: float) -> np.ndarray:
    """A relative command v_r (N−1, 6) along the closing pattern of the normals n_closing
    (paper (30): v_r = s ṙ J_r n̂) reshaped, with the given weight in [0, 1], into the
    pure-squeeze pattern of n_squeeze (:func:`squeeze_pattern`; the same sense as n_closing,
    both outward or both inward) that changes the mean pad force along the normals at the same
    rate.

    Once the pads rest on the object the closing pattern no longer moves them: its accumulated
    set-point error presses them with J_rᵀ J_r n̂ (the path graph's Laplacian of the normals),
    radial at the inner pads but turned towards the neighbour at both ends (30° at N = 3, 60° at
    N = 6, 67.5° at N = 8), beyond what the pad friction holds from N ≈ 4 on. The mean normal
    force rate of v_r is (1/N)⟨J_r n̂, v_r⟩; the squeeze pattern Σ_{i≤k} n̂_i times it gives
    every pad that rate along its own normal. For N = 2 both patterns are the same
    (J_r n̂ = 2 Σ_{i≤k} n̂_i) and v_r is returned unchanged. The rotational rows are kept.
    """
    v = np.asarray(v_r, dtype=float)
    w = min(max(float(weight), 0.0), 1.0)
    if w <= 0.0 or v.shape[0] < 2:
        return v
    c = closing_pattern(np.asarray(n_closing, dtype=float))
    rate = float(np.sum(v[:, :3] * c)) / (v.shape[0] + 1)
    out = v.copy()
    out[:, :3] = (1.0 - w) * v[:, :3] + w * rate * squeeze_pattern(
        np.asarray(n_squeeze, dtype=float))
    return out


def squeeze_moments(n_hat: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Pair moments per newton that make the squeeze free of pad torques: (N−1, 3) [m].

    m_k = Σ_{j≤k} r_j,j+1 × f_j with f_j the force of :func:`squeeze_pattern` and
    r_j,j+1 = r_j − r_j+1 (see the module docstring). n_hat, r: (N, 3) unit inward normals and
    the grasp offsets r_i [m].
    """
    f = squeeze_pattern(n_hat)  # (N−1, 3) per newton
    return np.cumsum(np.cross(r[:-1] - r[1:], f), axis=0)


def relative_rotation_target(q: np.ndarray, e_rot: np.ndarray) -> np.ndarray:
    """q_r^d (N−1, 4) for which the relative orientation error of the end-effector
    orientations q (N, 4) wxyz is the world-frame vector e_rot (N−1, 3) (2ΔηΔε = e_rot).

    The error of (25) is R_k+1 ∘ Δq_r,k = q_k ⋆ q_r,k^d* ⋆ q_k+1*; with T the rotation whose
    2ΔηΔε is e_rot, q_r,k^d = q_k+1* ⋆ T* ⋆ q_k.
    """
    mag = np.linalg.norm(e_rot, axis=1, keepdims=True)
    if np.any(mag >= 1.0):
        raise ControllerError(f"relative orientation preload {mag.max():.3f}: allowed < 1 "
                              "(2ΔηΔε = sin θ)")
    phi = e_rot * np.where(mag > 1e-12, np.arcsin(np.minimum(mag, 1.0))
                           / np.maximum(mag, 1e-12), 1.0)
    T = quat.from_rotvec(phi)
    return quat.normalize(quat.mul(quat.mul(quat.conj(q[1:]), quat.conj(T)), q[:-1]))


def moment_preload(q: np.ndarray, n_hat: np.ndarray, r: np.ndarray, force: float,
                   kappa_r: float) -> np.ndarray | None:
    """The relative orientation set point q_r^d (N−1, 4) that makes a squeeze of ``force``
    [N] per pad free of pad moments, from the current end-effector orientations q (N, 4);
    None when κ_r ≤ 0 (no rotational spring to carry it). For N = 2 the moments are zero and
    q_r^d is the current relative orientation."""
    if kappa_r <= 0:
        return None
    m = force * squeeze_moments(n_hat, r)  # (N−1, 3) [N m]
    return relative_rotation_target(q, -m / kappa_r)


def squeeze_set_point(p_r: np.ndarray, q: np.ndarray, n_hat: np.ndarray, r: np.ndarray,
                      force: float, k_r: float, kappa_r: float
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """x_r^d of a pure squeeze from the current relative positions p_r (N−1, 3): every pad
    pressed with ``force`` along its normal and no moment on any pad. Returns
    p_r^d = p_r + (F/k_r) Σ_{i≤k} n̂_i and q_r^d of :func:`moment_preload` (None: keep)."""
    return p_r + (force / k_r) * squeeze_pattern(n_hat), moment_preload(q, n_hat, r, force,
                                                                          kappa_r)


class MomentPreload:
    """The relative orientation set point of a moment-free squeeze, for a grasp whose
    squeeze changes (the teleoperation session: the operator sets it with the fingers).

    Fixed at the latch: the end-effector orientations q_latch (N, 4) and the inward normals
    n̂ (N, 3). :meth:`update` takes the current pad positions p (N, 3) (for the levers
    r_k − r_k+1 = p_k − p_k+1) and the squeeze per pad [N], and returns q_r^d (N−1, 4), the set
    point that puts F m_k on the rotational springs while the pads keep their latched
    orientations, or None when nothing changed by more than ``tol`` newtons (or N = 2, or
    κ_r ≤ 0: no moments to cancel or no spring to carry them).
    """

    def __init__(self, q_latch: np.ndarray, n_hat: np.ndarray, kappa_r: float,
                 tol: float = 0.2) -> None:
        self.q = np.array(q_latch, dtype=float)
        self.n_hat = np.array(n_hat, dtype=float)
        self.kappa_r = float(kappa_r)
        self.tol = tol
        self.force = 0.0
        self.active = self.q.shape[0] >= 3 and self.kappa_r > 0

    def update(self, p: np.ndarray, force: float) -> np.ndarray | None:
        if not self.active or not math.isfinite(force):
            return None
        force = max(0.0, float(force))
        if abs(force - self.force) < self.tol:
            return None
        self.force = force
        return moment_preload(self.q, self.n_hat, np.asarray(p, dtype=float), force,
                              self.kappa_r)


class SqueezeSensing:
    """Each pad's squeeze from the wrist F/T readings: tared, filtered, with contact detection.

    Args:
        n: number of pads.
        dt: sample period [s].
        cutoff_hz: first-order low-pass cut-off of the squeeze [Hz].
        threshold: smallest contact threshold on the filtered squeeze [N].
        sigmas: the threshold is at least this many standard deviations of the filtered
            noise measured while taring.
        hold: the filtered squeeze must stay above the threshold this long [s] to count as
            contact (and below half of it as long to count as released).

    Use: :meth:`tare_sample` with the pads in free space (a window of samples), :meth:`tare`
    to fix the bias and the threshold, then :meth:`update` every period.
    """

    def __init__(self, n: int, dt: float, *, cutoff_hz: float = 20.0, threshold: float = 1.0,
                 sigmas: float = 5.0, hold: float = 0.003) -> None:
        self.n, self.dt = n, dt
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)
        self.min_threshold, self.sigmas = threshold, sigmas
        self.hold_n = max(1, int(round(hold / dt)))
        self._tare: list[np.ndarray] = []
        self.bias = np.zeros(n)
        self.threshold = threshold
        self.noise_std = 0.0
        self.filtered = np.zeros(n)
        self._above = np.zeros(n, dtype=int)
        self._below = np.zeros(n, dtype=int)
        self.contact = np.zeros(n, dtype=bool)

    def tare_sample(self, raw: np.ndarray) -> None:
        """One free-space sample of the raw squeeze (N,) [N] for the tare."""
        self._tare.append(np.asarray(raw, dtype=float).copy())

    def tare(self) -> None:
        """Bias = the free-space mean; threshold = max(``threshold``, ``sigmas`` σ_f), σ_f the
        filtered noise's standard deviation predicted from the raw samples' spread."""
        if len(self._tare) < 10:
            raise ControllerError(f"tare: {len(self._tare)} free-space samples; allowed ≥ 10")
        x = np.asarray(self._tare)
        self.bias = x.mean(axis=0)
        raw_std = float(np.max(x.std(axis=0)))
        # white noise through y += α (x − y): var_y = α / (2 − α) var_x
        self.noise_std = raw_std * math.sqrt(self.alpha / (2.0 - self.alpha))
        self.threshold = max(self.min_threshold, self.sigmas * self.noise_std)
        self.filtered = np.zeros(self.n)
        self._above[:] = 0
        self._below[:] = 0
        self.contact = np.zeros(self.n, dtype=bool)
        self._tare = []

    def update(self, raw: np.ndarray) -> np.ndarray:
        """Filter one raw squeeze sample (N,) [N]; returns the filtered, tared squeeze."""
        x = np.asarray(raw, dtype=float) - self.bias
        self.filtered = self.filtered + self.alpha * (x - self.filtered)
        up = self.filtered > self.threshold
        down = self.filtered < 0.5 * self.threshold
        self._above = np.where(up, self._above + 1, 0)
        self._below = np.where(down, self._below + 1, 0)
        self.contact = np.where(self._above >= self.hold_n, True,
                                np.where(self._below >= self.hold_n, False, self.contact))
        return self.filtered


class LoadCompensation:
    """Feed the object's measured load forward: h_ff = −w LP(h_c^m) (not in the paper).

    (20) has no term for the object's weight, so an unknown object makes the cooperative
    impedance sag by m g / k_c (1 cm for 0.5 kg at k_c = 500 N/m, 16 cm for 8 kg) and the team
    does not take it where it is sent. A real LWR compensates a configured or identified
    payload; this does it from the measured (tared) wrist wrenches mapped to the object frame,
    h_c^m = Wᵀ h^m: a first-order low-pass of ``cutoff_hz`` while armed (always, with
    ``track_unarmed``: the estimate is then current when it is armed), faded in over
    ``ramp_s`` once armed and out once disarmed; :meth:`freeze` then holds the estimate (a
    payload identified once, so that the sensor noise adds a constant, not a velocity error).
    The low-pass still passes the noise below its cutoff, and a freeze keeps the sample it
    happens to hold as a constant offset (about 0.2 N on the object at N = 6, 0.4 mm of
    cooperative error at k_c = 500 N/m); :meth:`average` before it makes the frozen estimate
    the mean of h_c^m over the time in between instead.
    The caller (``host.controller.tick.ControlTick``) adds M_c⁻¹ h_ff to the desired
    acceleration that (20) feeds forward as M_c v̇_c^d.
    """

    def __init__(self, cutoff_hz: float = 2.0, ramp_s: float = 0.2, *,
                 track_unarmed: bool = False) -> None:
        self.cutoff_hz, self.ramp_s = cutoff_hz, ramp_s
        self.track_unarmed = track_unarmed
        self.h = np.zeros(6)
        self.w = 0.0
        self.armed = False
        self.frozen = False
        self._sum: np.ndarray | None = None  # h_c^m summed since average() (None: not asked)
        self._n = 0

    def arm(self) -> None:
        self.armed = True

    def disarm(self) -> None:
        """Fade the feed-forward out (the estimate goes on with ``track_unarmed``)."""
        self.armed = False

    def average(self) -> None:
        """Average h_c^m from now on: :meth:`freeze` then holds that mean, not the low-pass's
        last value."""
        self._sum, self._n = np.zeros(6), 0

    def freeze(self) -> None:
        """Hold the estimate from now on: the mean since :meth:`average` when it was asked
        (and has samples), else the low-pass's current value."""
        if self._sum is not None and self._n > 0:
            self.h = self._sum / self._n
        self._sum = None
        self.frozen = True

    @property
    def h_ff(self) -> np.ndarray:
        """The feed-forward now, −w LP(h_c^m) (6,) [N; N m]."""
        return -self.w * self.h

    def step(self, h_c_m: np.ndarray, dt: float) -> np.ndarray | None:
        """One period: update the estimate from h_c^m (6,) [N; N m]; returns h_ff (6,) or None
        while it is not (yet) applied."""
        if (self.armed or self.track_unarmed) and not self.frozen:
            h_c_m = np.asarray(h_c_m, dtype=float)
            a = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
            self.h = self.h + a * (h_c_m - self.h)
            if self._sum is not None:
                self._sum += h_c_m
                self._n += 1
        target = 1.0 if self.armed else 0.0
        step = dt / self.ramp_s if self.ramp_s > 0 else 1.0
        self.w = min(target, self.w + step) if self.w < target else max(target, self.w - step)
        if self.w <= 0.0:
            return None
        return -self.w * self.h


__all__ = ["LoadCompensation", "as_pure_squeeze", "MomentPreload", "closing_pattern",
           "squeeze_pattern", "squeeze_moments", "relative_rotation_target", "moment_preload",
           "squeeze_set_point", "SqueezeSensing"]
