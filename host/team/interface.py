"""The robot-team interface: what a team (simulated or real) gives the controller and takes back.

Everything is in the world frame {w} and in SI units. Twists and wrenches are stacked
[linear; angular] = [ṗ; ω] and [force; torque], as in the paper's (1). A team of N robots with
7 joints each (KUKA LWR 4+ in the paper) is described per robot, so arrays carry a leading
axis of length N.

This package is the seam between the control law and the robots: what a team gives (its
:class:`TeamObservation`), what it takes (joint torques, within its :class:`TeamLimits`) and its
clock (``dt``, the observation's ``t``). The MuJoCo team in ``sim/team/`` implements
:class:`RobotTeam` (and :class:`EvaluatedTeam`, what a simulator can tell about the object that
a real team cannot); the control law (``host.controller``) consumes it. It imports nothing but
numpy, so both sides depend on it and on nothing of each other, and a real team (a lab's arms
behind their own driver) implements it without MuJoCo or the control law.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["TeamObservation", "TeamLimits", "RobotTeam", "EvaluatedTeam"]


@dataclass
class TeamObservation:
    """One sample of the team's state (world frame, SI).

    Attributes:
        t: sample time [s] (sim time, or host monotonic time on real robots).
        q: joint positions [rad]                                   # (N, 7)
        dq: joint velocities [rad/s]                               # (N, 7)
        p: end-effector (contact pad) positions p_i [m]            # (N, 3)
        quat: end-effector orientations q_i, unit, wxyz            # (N, 4)
        v: end-effector twists v_i = [ṗ_i; ω_i] [m/s; rad/s]       # (N, 6)
        J: end-effector Jacobians, v_i = J_i dq_i, linear rows first  # (N, 6, 7)
        Mq: joint-space inertia M_q,i [kg m², …]                   # (N, 7, 7)
        bias: Coriolis + centrifugal + gravity joint torques [N m] # (N, 7)
        h_m: measured external wrench ON each end effector [N; N m] (noise included)  # (N, 6)
    """

    t: float
    q: np.ndarray
    dq: np.ndarray
    p: np.ndarray
    quat: np.ndarray
    v: np.ndarray
    J: np.ndarray
    Mq: np.ndarray
    bias: np.ndarray
    h_m: np.ndarray

    @property
    def n_robots(self) -> int:
        """N, the number of robots in the team."""
        return int(self.p.shape[0])

    def validate(self) -> None:
        """Check shapes and finiteness; raise ValueError naming the field, its shape and what
        is allowed. Not called in the 1 kHz path (the controller trusts its team)."""
        n = self.n_robots
        nj = int(self.q.shape[1]) if self.q.ndim == 2 else -1
        want = {
            "q": (n, nj), "dq": (n, nj), "p": (n, 3), "quat": (n, 4), "v": (n, 6),
            "J": (n, 6, nj), "Mq": (n, nj, nj), "bias": (n, nj), "h_m": (n, 6),
        }
        for name, shape in want.items():
            arr = np.asarray(getattr(self, name))
            if arr.shape != shape:
                raise ValueError(f"TeamObservation.{name} has shape {arr.shape}; allowed: {shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"TeamObservation.{name} contains NaN or inf; allowed: finite")
        if n < 2:
            raise ValueError(f"TeamObservation has N = {n} robots; allowed: N >= 2")
        if not np.isfinite(self.t):
            raise ValueError(f"TeamObservation.t = {self.t!r}; allowed: finite seconds")


@dataclass(frozen=True)
class TeamLimits:
    """What the team accepts: joint torques within ±``tau_max`` (the team clips beyond, and
    counts it) and the joint ranges (SI units, per robot).

    Attributes:
        tau_max: joint torque limits [N m]             # (N, 7)
        q_min: lower joint limits [rad]                # (N, 7)
        q_max: upper joint limits [rad]                # (N, 7)
    """

    tau_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray

    def margin(self, q: np.ndarray) -> float:
        """The smallest distance of the joints ``q`` (N, 7) from their limits [rad] (negative
        when one is beyond)."""
        return float(np.min(np.minimum(q - self.q_min, self.q_max - q)))


@runtime_checkable
class RobotTeam(Protocol):
    """A team of N torque-controlled manipulators holding one object.

    A simulator adds what it likes (the object's pose for evaluation, ``reset()``); the
    controller only uses these members.
    """

    n_robots: int  # N
    dt: float  # control period [s]

    def observe(self) -> TeamObservation:
        """The team's state now."""
        ...

    def apply(self, tau: np.ndarray) -> None:
        """Set the joint torques [N m] # (N, 7) held during the next control period."""
        ...

    def step(self) -> None:
        """Advance one control period."""
        ...

    def limits(self) -> TeamLimits:
        """Its joint torque and position limits."""
        ...

    def close(self) -> None:
        """Release the team (a real one: hold, or brake); idempotent."""
        ...


@runtime_checkable
class EvaluatedTeam(Protocol):
    """What a simulated team also tells, for evaluation and recording only: the object's true
    state and the pads' contact forces. Neither the controller nor the operator reads these;
    the session records them (``/sim/object``) and the reports judge the run by them."""

    clip_count: int  # torque commands clipped at the joint limits so far

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's position [m] # (3,) and orientation, unit wxyz # (4,)."""
        ...

    def object_velocity(self) -> np.ndarray:
        """The object's twist [m/s; rad/s] # (6,)."""
        ...

    def pad_contact_forces(self) -> np.ndarray:
        """Each pad's normal contact force on the object [N] # (N,)."""
        ...

    def object_on_support(self) -> bool:
        """Whether the object touches its support (the table)."""
        ...
