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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FrictionCompensation:
    """τ_f = f̂_c tanh(q̇ / q̇_s) + d̂ q̇ (N, 7) [N m], added to the commanded torques.

    coulomb: identified Coulomb friction per joint [N m]; viscous: identified viscous
    coefficient [N m s/rad]; smoothing: q̇_s [rad/s]; reference: the Coulomb term led by the
    reference's joint velocity (module doc).
    """

    coulomb: float = 0.0
    viscous: float = 0.0
    smoothing: float = 0.002
    reference: bool = True  # Coulomb term from q̇ + q̇_ref (the module doc)

    def __post_init__(self) -> None:
        if self.coulomb < 0 or self.viscous < 0 or not self.smoothing > 0:
            raise ValueError(f"friction compensation {self}: allowed coulomb, viscous >= 0 "
                             "and smoothing > 0")

    @property
    def active(self) -> bool:
        return self.coulomb > 0 or self.viscous > 0

    def torque(self, dq: np.ndarray, dq_ref: np.ndarray | None = None) -> np.ndarray:
        """The compensation torques for joint velocities dq (N, 7) [rad/s]; dq_ref (N, 7)
        [rad/s], the joint velocity the reference asks for, leads the Coulomb term when
        ``reference`` is set (ignored otherwise, and None: dq alone)."""
        dq = np.asarray(dq, dtype=float)
        lead = dq if dq_ref is None or not self.reference else dq + dq_ref
        return self.coulomb * np.tanh(lead / self.smoothing) + self.viscous * dq


__all__ = ["FrictionCompensation"]
