"""Joint friction compensation (not in the paper): what a torque-controlled arm adds.

The paper's control law (20), (24) assumes the joint torques act on the links as commanded.
A real LWR's joints keep a residual Coulomb and viscous friction behind the joint-torque loop;
unknown to the subtask controller, it makes the cooperative motion lag (a Coulomb band of
equilibria) and, summed over N arms, grows with the team. A real controller adds a friction
model identified on the robot: τ_f = f̂_c tanh(q̇ / q̇_s) + d̂ q̇ per joint, with f̂_c and d̂ the
identified Coulomb and viscous coefficients (an identification is never exact: the defaults of
the experiments use 80 % of the simulated values) and q̇_s a smoothing speed that keeps the
compensation continuous through zero velocity (no chatter on measurement noise).

A joint at rest is held by its dry friction, and a compensation read from the measured q̇ does
nothing there: the arm starts, and turns round, only once the impedance error has grown past
the friction (measured in experiment (i), N = 2, 0.05 N m per joint: the mean y error hardly
moved with or without the model, −9.4e-5 against −9.6e-5 m/s). With ``reference`` (the
default) the Coulomb term is read from q̇ + q̇_ref instead, q̇_ref the joint velocity the
reference asks for (the controller passes J^#(W v_c^d), the cooperative part), so that the
compensation leads the motion out of rest and through its reversals, as a friction
feed-forward from the desired trajectory does on a real arm.

Two additions keep it right where the identification is not (the default compensation of the
experiments knows 80 % of the friction):

- **The measured part only while the reference moves.** Read from q̇ + q̇_ref, the Coulomb term
  of a joint that breaks away from rest jumps from 0 to f̂_c (tanh of q̇ / q̇_s, q̇_s = 2 mrad/s):
  a kick that throws an arm past its set point whenever the impedance (or the integral action
  of ``host.controller.integral``) frees it from its dry friction. The measured q̇ therefore
  leads the Coulomb term only while the cooperative reference moves (``gate``: 1 while
  ‖v_c^d‖ > 0, fading to 0 over ``rest_release_s`` after it stops); at rest the integral
  action alone moves a joint held by its friction.
- **Online identification of the Coulomb coefficient** (``adapt_rate`` γ; a friction
  observer of the model's parameter, the classical adaptive Coulomb compensation): per joint,
  while the reference moves it, ḟ̂_c = γ tanh(q̇_ref / q̇_s) τ_fb, τ_fb the joint torque of the
  cooperative feedback (J_iᵀ Λ_i W_i M_c⁻¹ (−D_c e_v − h_c^K + h_c^I)): a joint whose feedback
  keeps pushing it the way the reference moves it meets more friction than the model knows,
  one it holds back less. Inertia and load errors push with and against the motion in turn
  and average out; friction pushes against it throughout. f̂_c stays within ``adapt_range``
  of the identified value (the identification's own uncertainty), so that a disturbance the
  model does not describe cannot drive it far.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FrictionCompensation:
    """τ_f = f̂_c tanh(lead / q̇_s) + d̂ q̇ (N, 7) [N m], added to the commanded torques.

    coulomb: identified Coulomb friction per joint [N m]; viscous: identified viscous
    coefficient [N m s/rad]; smoothing: q̇_s [rad/s]; reference: the Coulomb term led by the
    reference's joint velocity (module doc); measured: the measured q̇ leads it too, while the
    reference moves (``rest_release_s`` [s]: its fade after the reference stops);
    adapt_rate: γ of the online identification of f̂_c [1/s] (0: off),
    adapt_range: the bounds of f̂_c as multiples of ``coulomb``.
    """

    coulomb: float = 0.0
    viscous: float = 0.0
    smoothing: float = 0.002
    reference: bool = True  # Coulomb term from q̇ + q̇_ref (the module doc)
    measured: bool = True  # the measured q̇ leads the Coulomb term too (while the reference moves)
    rest_release_s: float = 0.5
    adapt_rate: float = 0.0
    adapt_range: tuple[float, float] = (0.8, 1.5)
    adapt_speed: float = 0.05  # a joint learns at the full rate from this |q̇_ref| on [rad/s]

    def __post_init__(self) -> None:
        lo, hi = self.adapt_range
        if (self.coulomb < 0 or self.viscous < 0 or not self.smoothing > 0
                or self.rest_release_s < 0 or self.adapt_rate < 0 or not 0 <= lo <= 1 <= hi):
            raise ValueError(f"friction compensation {self}: allowed coulomb, viscous, "
                             "rest_release_s, adapt_rate >= 0, smoothing > 0 and "
                             "adapt_range (lo, hi) with 0 <= lo <= 1 <= hi")

    @property
    def active(self) -> bool:
        return self.coulomb > 0 or self.viscous > 0

    def torque(self, dq: np.ndarray, dq_ref: np.ndarray | None = None,
               coulomb: np.ndarray | float | None = None, gate: float = 1.0) -> np.ndarray:
        """The compensation torques for joint velocities dq (N, 7) [rad/s]; dq_ref (N, 7)
        [rad/s], the joint velocity the reference asks for, leads the Coulomb term when
        ``reference`` is set (ignored otherwise, and None: dq alone); ``coulomb``: the
        Coulomb coefficients to use (N, 7) [N m] (None: ``coulomb``); ``gate`` in [0, 1]: the
        share of the measured dq in the lead when dq_ref is given (:class:`FrictionState`)."""
        dq = np.asarray(dq, dtype=float)
        if dq_ref is None or not self.reference:
            lead = dq
        elif self.measured and gate > 0:
            lead = dq_ref + gate * dq
        else:
            lead = np.asarray(dq_ref, dtype=float)
        fc = self.coulomb if coulomb is None else coulomb
        return fc * np.tanh(lead / self.smoothing) + self.viscous * dq

    def adapt(self, coulomb: np.ndarray, tau_fb: np.ndarray, dq_ref: np.ndarray,
              dt: float) -> np.ndarray:
        """One step of the online identification: f̂_c (N, 7) [N m] after dt [s] of the
        cooperative feedback's joint torques tau_fb (N, 7) [N m] while the reference asks for
        dq_ref (N, 7) [rad/s] (module doc); bounded by ``adapt_range``."""
        if self.adapt_rate <= 0 or dt <= 0:
            return coulomb
        s = np.clip(np.asarray(dq_ref, dtype=float) / self.adapt_speed, -1.0, 1.0)
        f = coulomb + self.adapt_rate * dt * s * np.asarray(tau_fb, dtype=float)
        lo, hi = self.adapt_range
        return np.clip(f, lo * self.coulomb, hi * self.coulomb)


class FrictionState:
    """What the compensation keeps between control periods: the identified Coulomb
    coefficients f̂_c (N, 7) [N m] and the gate of the measured q̇ (1 while the reference
    moves, fading to 0 over ``rest_release_s`` once it is still)."""

    def __init__(self, model: FrictionCompensation, n_robots: int, n_joints: int = 7) -> None:
        self.model = model
        self.coulomb = np.full((n_robots, n_joints), float(model.coulomb))
        self.gate = 0.0

    def torque(self, dq: np.ndarray, dq_ref: np.ndarray | None, moving: bool,
               dt: float, tau_fb: np.ndarray | None = None) -> np.ndarray:
        """The compensation for this period, then the state advanced by dt [s]: the gate
        (``moving``: the reference asks for motion) and, while moving, f̂_c from the
        cooperative feedback's joint torques tau_fb (N, 7) [N m]."""
        m = self.model
        if moving:
            self.gate = 1.0
        elif dt > 0:
            self.gate = (max(0.0, self.gate - dt / m.rest_release_s) if m.rest_release_s > 0
                         else 0.0)
        tau = m.torque(dq, dq_ref, self.coulomb, self.gate)
        if moving and dq_ref is not None and tau_fb is not None:
            self.coulomb = m.adapt(self.coulomb, tau_fb, dq_ref, dt)
        return tau


__all__ = ["FrictionCompensation", "FrictionState"]
