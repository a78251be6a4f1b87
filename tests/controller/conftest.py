"""A simple simulated team for the controller's tests (no MuJoCo).

Each robot is a 6-DoF "double integrator" end effector driven through a redundant, constant
7-joint map: v_i = J_i q̇_i (J_i = [I₆ | j_i], 6 × 7), joint inertia M_q,i constant SPD, so the
task-space inertia Λ_i = (J_i M_q,i⁻¹ J_iᵀ)⁻¹ is a full (coupled) SPD matrix and J̇_i = 0. The
joint bias is gravity of the end-effector mass. The object (optional) is a rigid body held at
each contact by a stiff 6-DoF spring-damper (the grasp); it yields the measured wrenches h^m.
"""

from __future__ import annotations

import numpy as np
import pytest

from host.controller import quaternion as quat
from host.team.interface import TeamLimits, TeamObservation

G = np.array([0.0, 0.0, -9.81])


class SpringObject:
    """Rigid body coupled to N contacts by 6-DoF springs (force on robot i returned)."""

    def __init__(self, p: np.ndarray, q: np.ndarray, mass: float = 1.0,
                 inertia: float = 0.01, k: float = 4000.0, d: float = 40.0,
                 k_rot: float = 40.0, d_rot: float = 0.4, gravity: bool = False) -> None:
        n = p.shape[0]
        self.p = p.mean(axis=0)
        self.q = quat.IDENTITY.copy()
        self.v = np.zeros(6)
        self.a = p - self.p  # attachment points in {o} (R_o = I at start)
        self.b = quat.mul(quat.conj(np.broadcast_to(self.q, (n, 4))), q)  # q_i = q_o ⋆ b_i
        self.m, self.I = mass, inertia
        self.k, self.d, self.k_rot, self.d_rot = k, d, k_rot, d_rot
        self.gravity = gravity
        self.rest = np.zeros((n, 3))  # squeeze: rest offset of the springs along a_i [m]

    def wrench_on_robots(self, p: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        R = quat.to_matrix(self.q)
        ra = self.a @ R.T  # (N, 3)
        pa = self.p + ra + self.rest @ R.T
        va = self.v[:3] + np.cross(self.v[3:], ra)
        f = -self.k * (p - pa) - self.d * (v[:, :3] - va)
        qt = quat.mul(np.broadcast_to(self.q, q.shape), self.b)
        err = quat.to_rotvec(quat.mul(q, quat.conj(qt)))
        t = -self.k_rot * err - self.d_rot * (v[:, 3:] - self.v[3:])
        return np.concatenate([f, t], axis=1)

    def energy(self, p: np.ndarray, q: np.ndarray) -> float:
        R = quat.to_matrix(self.q)
        ra = self.a @ R.T
        pa = self.p + ra + self.rest @ R.T
        qt = quat.mul(np.broadcast_to(self.q, q.shape), self.b)
        err = quat.to_rotvec(quat.mul(q, quat.conj(qt)))
        kin = 0.5 * self.m * self.v[:3] @ self.v[:3] + 0.5 * self.I * self.v[3:] @ self.v[3:]
        return float(kin + 0.5 * self.k * np.sum((p - pa) ** 2)
                     + 0.5 * self.k_rot * np.sum(err ** 2))

    def step(self, dt: float, h_robot: np.ndarray, p: np.ndarray) -> None:
        R = quat.to_matrix(self.q)
        ra = self.a @ R.T
        f = -h_robot[:, :3].sum(axis=0)
        t = -h_robot[:, 3:].sum(axis=0) + np.cross(ra, -h_robot[:, :3]).sum(axis=0)
        if self.gravity:
            f = f + self.m * G
        self.v[:3] += dt * f / self.m
        self.v[3:] += dt * t / self.I
        self.p = self.p + dt * self.v[:3]
        self.q = quat.normalize(quat.mul(quat.from_rotvec(self.v[3:] * dt), self.q))


class PointTeam:
    """N redundant double-integrator end effectors (see module doc); implements RobotTeam."""

    def __init__(self, n: int, seed: int = 0, radius: float = 0.15, with_object: bool = True,
                 substeps: int = 4, dt: float = 1e-3, ee_mass: float = 2.0,
                 gravity: bool = True, **object_kw) -> None:
        rng = np.random.default_rng(seed)
        self.n_robots = n
        self.dt = dt
        self.substeps = substeps
        ang = 2 * np.pi * np.arange(n) / n + rng.uniform(-0.3, 0.3, n)
        self.p = np.stack([radius * np.cos(ang), radius * np.sin(ang),
                           0.5 + rng.uniform(-0.05, 0.05, n)], axis=1)
        # end effectors facing the centre (z axis inward), with some random roll
        self.quat = quat.normalize(np.array([quat.from_rotvec(np.array([0.0, 0.0, a]) )
                                             for a in ang + rng.uniform(-0.2, 0.2, n)]))
        self.v = np.zeros((n, 6))
        self.qj = rng.normal(scale=0.3, size=(n, 7))
        self.dqj = np.zeros((n, 7))
        self.J = np.zeros((n, 6, 7))
        self.Mq = np.zeros((n, 7, 7))
        for i in range(n):
            # LWR-like apparent inertia at the pad: ~2–4 kg, ~0.1–0.3 kg m², mildly coupled;
            # a 7th (redundant) joint with a small lever and its own inertia
            a = rng.normal(scale=0.2, size=(6, 6))
            lam0 = np.diag([ee_mass] * 3 + [0.15] * 3) + 0.5 * a @ a.T * np.diag(
                [1.0] * 3 + [0.1] * 3)
            lam0 = 0.5 * (lam0 + lam0.T)
            self.J[i, :, :6] = np.eye(6)
            self.J[i, :, 6] = rng.normal(scale=0.1, size=6)
            self.Mq[i, :6, :6] = lam0
            self.Mq[i, 6, 6] = 0.5
        self.Mqi = np.linalg.inv(self.Mq)
        self.Lam = np.linalg.inv(self.J @ self.Mqi @ np.swapaxes(self.J, 1, 2))
        self.gravity = gravity
        self.obj = SpringObject(self.p, self.quat, **object_kw) if with_object else None
        self.t = 0.0
        self.tau = np.zeros((n, 7))
        self.h_m = np.zeros((n, 6))

    def _bias(self) -> np.ndarray:
        if not self.gravity:
            return np.zeros((self.n_robots, 7))
        g_task = np.zeros((self.n_robots, 6))
        g_task[:, 2] = 9.81 * self.Lam[:, 0, 0]  # weight of the translational mass (+z up)
        return np.einsum("nji,nj->ni", self.J, g_task)

    def observe(self) -> TeamObservation:
        return TeamObservation(t=self.t, q=self.qj.copy(), dq=self.dqj.copy(), p=self.p.copy(),
                               quat=self.quat.copy(), v=self.v.copy(), J=self.J.copy(),
                               Mq=self.Mq.copy(), bias=self._bias(), h_m=self.h_m.copy())

    def apply(self, tau: np.ndarray) -> None:
        self.tau = np.array(tau, dtype=float)

    def step(self) -> None:
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            if self.obj is not None:
                self.h_m = self.obj.wrench_on_robots(self.p, self.quat, self.v)
            ext = np.einsum("nji,nj->ni", self.J, self.h_m)
            ddq = np.einsum("nij,nj->ni", self.Mqi, self.tau + ext - self._bias())
            self.dqj += h * ddq
            self.qj += h * self.dqj
            self.v = np.einsum("nij,nj->ni", self.J, self.dqj)
            self.p = self.p + h * self.v[:, :3]
            self.quat = quat.normalize(quat.mul(quat.from_rotvec(self.v[:, 3:] * h), self.quat))
            if self.obj is not None:
                self.obj.step(h, self.h_m, self.p)
        self.t += self.dt

    def limits(self) -> TeamLimits:
        """No joint limits to speak of: a point team's joints are abstract."""
        big = np.full((self.n_robots, 7), 1e6)
        return TeamLimits(tau_max=big, q_min=-big, q_max=big)

    def close(self) -> None:
        """Nothing to release."""

    def kinetic(self) -> float:
        return float(0.5 * np.einsum("ni,nij,nj->", self.dqj, self.Mq, self.dqj))


@pytest.fixture
def point_team():
    return PointTeam
