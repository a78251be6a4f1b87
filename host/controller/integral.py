"""Integral action on the cooperative subtask's pose error (not in the paper): what a real
torque-controlled arm's Cartesian controller adds against the disturbances its model lacks.

The paper's cooperative law (20)–(21) is an impedance: a constant disturbance wrench d on the
object frame leaves a constant pose error d / k_c. On the LWR team such disturbances are the
joint friction the identified model misses (an identification is never exact; at 0.05 N m per
joint, ten times the default, the 20 % the model does not know leaves (i) with a mean velocity
error of −7e-5 m/s at N = 2, three times the paper's), the part of a heavy object's load the
feed-forward has not identified, and the drag of the table on an object still resting on it. A
constant error d / k_c that changes between the start and the end of a motion is what the
paper's mean velocity error measures. The integral term

    h_c^I = −K_I z,   ż = e_c = [Δp_c; 2Δη_c Δε_c]   (the error of (21), world frame)

added to h_c^cmd of (20) drives the error of a constant disturbance to zero, as the integral
part of an industrial arm's PID does. Three safeguards keep the impedance behaviour the paper
asks for everywhere else:

- **Bounded** (anti-windup by clamping): |K_I,j z_j| ≤ ``limit_j``, a few newtons and tenths of a
  newton metre, the order of the disturbances above; the integral cannot add more than that
  to the cooperative wrench, so a blocked motion (the object pressed on a table) meets the
  impedance plus at most ``limit``, never a wound-up integrator.
- **Only near the set point** (conditional integration): z integrates only while the error is
  inside ``band`` (position [m], rotation [rad]); a transient (the lift-off, an impact, an
  operator's fast move) freezes it instead of winding it up.
- **Restarted with each grasp** (:meth:`CooperativeIntegral.reset` at ``TeamController.latch``).

Stability: with the team's cooperative inertia M (the closed loop of (20) keeps the team's own
inertia, M_c) and D, k, K_I the same on the three translational (rotational) axes, the loop
decouples along M's eigenvectors into M_j s³ + D s² + k s + K_I, stable for K_I < D k / M_j
(Routh): the largest eigenvalue λ_max of M_c's translational or rotational block decides, and
the nearer K_I comes to D k / λ_max the less damped the loop's slow pair of poles. λ_max grows
with N and with the grasp's pose: in (i)'s held pose it is ≈ 58 kg at N = 2, 80 kg at N = 4
and 140–160 kg at N = 8 (rotation: up to 4.3 kg m² at N = 8). A fixed K_I = 1000 N/(m s) was
0.6 of D k / λ_max at N = 2 (damping ratio 0.16), 0.8 at N = 4 (0.06) and above the bound at
N = 8: the 0.3 Hz pair grew until the band and the clamp held it, and (i) at N = 8 reached a
vertical velocity error of 0.01 m/s in the window. The gain is therefore scheduled with the
inertia (:meth:`CooperativeIntegral.schedule`, every step): K_I = min(K_I nominal,
ρ D k / λ_max) per block, ρ (``Gains.integral_routh_share``, 0.3) the share of the Routh bound
it keeps: a damping ratio of the slow pair of ≈ 0.4 at N = 2, 0.35 at N = 4 and 0.25–0.27 at
N = 8 (≈ 520, 375 and 190–215 N/(m s)); in rotation the nominal 10 N m/(rad s) holds up to
λ_max = 2.25 kg m² (5.2 at N = 8, damping ratio 0.22 against 0.12). A change of the gain
rescales z so that h_c^I stays continuous (a bumpless gain change). The step that uses z is
the state before this period's error is added (z_k), so a single step from a fresh latch is
the paper's law.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CooperativeIntegral"]


class CooperativeIntegral:
    """The state z (6,) of the integral action and its update.

    Args:
        k_i: K_I per axis (6,) [N/(m s) ×3, N m/(rad s) ×3]; zero on an axis turns it off.
        limit: bound on |K_I,j z_j| per axis (6,) [N ×3, N m ×3].
        band: integrate only while ‖Δp_c‖ ≤ band[0] [m] and ‖2Δη Δε‖ ≤ band[1] [rad].

    ``k_i`` is the nominal gain; :meth:`schedule` lowers the gain in use (``k_i``) below it
    where the Routh bound of the cooperative inertia asks (module doc).
    """

    def __init__(self, k_i: tuple[float, ...], limit: tuple[float, ...],
                 band: tuple[float, float]) -> None:
        self.k_i_nominal = np.asarray(k_i, dtype=float).reshape(6)
        self.k_i = self.k_i_nominal.copy()  # the gain in use (scheduled, <= nominal)
        self.limit = np.asarray(limit, dtype=float).reshape(6)
        self.band = (float(band[0]), float(band[1]))
        on = self.k_i > 0
        #: |z_j| ≤ bound_j keeps |K_I,j z_j| ≤ limit_j (0 on an axis without integral)
        self.bound = np.where(on, self.limit / np.where(on, self.k_i, 1.0), 0.0)
        self.z = np.zeros(6)
        self.active = bool(np.any(on))

    def schedule(self, ceiling: np.ndarray) -> None:
        """Use K_I = min(nominal, ``ceiling``) (6,) [N/(m s) ×3, N m/(rad s) ×3] from now on;
        z is rescaled so that h_c^I = −K_I z does not jump, then clamped to the new bound."""
        if not self.active:
            return
        k = np.minimum(self.k_i_nominal, np.maximum(np.asarray(ceiling, dtype=float), 0.0))
        on = k > 0
        if np.array_equal(k, self.k_i):
            return
        self.z = np.where(on, self.z * self.k_i / np.where(on, k, 1.0), 0.0)
        self.k_i = k
        self.bound = np.where(on, self.limit / np.where(on, k, 1.0), 0.0)
        self.z = np.clip(self.z, -self.bound, self.bound)

    def reset(self) -> None:
        """Forget the integral (a new grasp)."""
        self.z = np.zeros(6)

    @property
    def wrench(self) -> np.ndarray:
        """h_c^I = −K_I z (6,) [N; N m], within ±``limit``."""
        return -self.k_i * self.z

    def inside_band(self, e_c: np.ndarray) -> bool:
        """Whether the pose error e_c (6,) [m; rad] is near enough the set point to integrate."""
        e = np.asarray(e_c, dtype=float)
        return bool(math.hypot(*e[:3]) <= self.band[0] and math.hypot(*e[3:]) <= self.band[1])

    def update(self, e_c: np.ndarray, dt: float) -> None:
        """Integrate the pose error e_c (6,) [m; rad] over dt [s] (inside the band only), the
        state clamped to its bound (anti-windup)."""
        if dt <= 0 or not self.active or not self.inside_band(e_c):
            return
        z = self.z + np.asarray(e_c, dtype=float) * dt
        self.z = np.clip(z, -self.bound, self.bound)
