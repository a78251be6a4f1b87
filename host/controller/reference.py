"""The subtask reference x_c^d, x_r^d of the paper's laws (20), (24) and its integrator.

:class:`SubtaskReference` is what the controller tracks (world frame, SI; relative quantities
in the pair layout of (13)); :class:`ReferenceIntegrator` integrates commanded subtask
velocities into it, carries the relative set points with the commanded object rotation and
freezes it when the operator is stale. Both are pure (numpy only);
``host.controller.team_controller`` re-exports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from host.controller import quaternion as quat
from host.controller.errors import GainError

__all__ = ["SubtaskReference", "ReferenceIntegrator"]


@dataclass
class SubtaskReference:
    """Desired subtask motion (world frame, SI); errors are taken as actual − desired.

    Relative quantities use the pair layout of (13): row k is the pair (k, k+1).
    """

    p_c_d: np.ndarray  # desired object position p_c^d [m]                   # (3,)
    q_c_d: np.ndarray  # desired object orientation q_c^d, wxyz              # (4,)
    v_c_d: np.ndarray  # desired object twist v_c^d [m/s; rad/s]             # (6,)
    dv_c_d: np.ndarray  # desired object acceleration v̇_c^d [m/s²; rad/s²]  # (6,)
    p_r_d: np.ndarray  # desired relative positions p_r,k^d [m] (0 = as latched)  # (N−1, 3)
    q_r_d: np.ndarray  # desired relative orientations q_{k+1}⁻¹⋆q_k, wxyz        # (N−1, 4)
    v_r_d: np.ndarray  # desired relative twists v_r^d [m/s; rad/s], world frame # (N−1, 6)

    @property
    def x_c_d(self) -> np.ndarray:
        """[p_c^d; q_c^d]   # (7,)"""
        return np.concatenate([self.p_c_d, self.q_c_d])

    @property
    def x_r_d(self) -> np.ndarray:
        """[p_r,k^d; q_r,k^d] per pair   # (N−1, 7)"""
        return np.concatenate([self.p_r_d, self.q_r_d], axis=1)

    def copy(self) -> SubtaskReference:
        return SubtaskReference(*(np.array(getattr(self, f.name), dtype=float)
                                  for f in fields(self)))


class ReferenceIntegrator:
    """Integrates commanded subtask velocities into a :class:`SubtaskReference`.

    ``command(v_c_d, v_r_d, dv_c_d)`` sets the commanded velocities (held until the next
    command); ``step(dt)`` advances the reference. ``freeze()`` (stale operator input,
    docs/session.md) holds the reference pose with zero velocities and keeps the grasp (x_r^d
    unchanged) until ``resume()``; commands given while frozen are stored but not used.

    Orientation: q_c^d ← exp(½ ω_c^d dt) ⋆ q_c^d (world-frame ω). Relative positions are
    carried with the desired object rotation (ṗ_r^d = v_r,lin^d + ω_c^d × p_r^d) so that a
    commanded squeeze stays along the normals when the object turns (``carry_relative``).
    Relative rotations (not commanded by the paper's mapping) use the world-frame ω_r^d mapped
    into {c_{k+1}} with the grasp orientations c_i when given (else {c_{k+1}} = {w}).
    """

    def __init__(self, ref: SubtaskReference, c: np.ndarray | None = None,
                 carry_relative: bool = True) -> None:
        self._ref = ref.copy()
        self._c = None if c is None else np.asarray(c, dtype=float)
        self._carry = carry_relative
        m = self._ref.p_r_d.shape[0]
        self._cmd_vc = np.array(self._ref.v_c_d, dtype=float)
        self._cmd_vr = np.array(self._ref.v_r_d, dtype=float).reshape(m, 6)
        self._cmd_dvc = np.array(self._ref.dv_c_d, dtype=float)
        self._frozen = False

    @property
    def frozen(self) -> bool:
        return self._frozen

    @property
    def reference(self) -> SubtaskReference:
        """The current reference (a live object: copy it to keep a snapshot)."""
        return self._ref

    def reset(self, ref: SubtaskReference) -> None:
        """Restart from ``ref`` (its velocities become the command)."""
        self.__init__(ref, self._c, self._carry)  # type: ignore[misc]  # a reset: construct anew

    def command(self, v_c_d: np.ndarray | None = None, v_r_d: np.ndarray | None = None,
                dv_c_d: np.ndarray | None = None) -> None:
        """Set commanded velocities; None keeps the previous value (dv_c_d None → 0)."""
        if v_c_d is not None:
            v = np.asarray(v_c_d, dtype=float).reshape(6)
            if not np.isfinite(v).all():
                raise GainError("v_c_d", v_c_d, "6 finite numbers [m/s; rad/s]")
            self._cmd_vc = v
        if v_r_d is not None:
            vr = np.asarray(v_r_d, dtype=float).reshape(self._cmd_vr.shape)
            if not np.isfinite(vr).all():
                raise GainError("v_r_d", v_r_d, f"{self._cmd_vr.shape} finite numbers")
            self._cmd_vr = vr
        self._cmd_dvc = (np.zeros(6) if dv_c_d is None
                         else np.asarray(dv_c_d, dtype=float).reshape(6))

    def freeze(self) -> None:
        """Hold the reference (v^d = 0, v̇^d = 0), keep the grasp."""
        self._frozen = True

    def resume(self) -> None:
        """Use the commanded velocities again."""
        self._frozen = False

    def step(self, dt: float, v_c_d: np.ndarray | None = None, v_r_d: np.ndarray | None = None,
             dv_c_d: np.ndarray | None = None) -> SubtaskReference:
        """Advance by dt [s] (optionally setting a new command first); returns the reference.

        Every field of the reference is a new array after the step (a caller may keep the old
        ones). The 3- and 4-vector algebra is done on Python floats (the same operations, in
        the same order, as ``quat.exp``, ``quat.mul``, ``quat.normalize`` and ``np.cross``).
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise GainError("dt", dt, "a finite time step > 0 [s]")
        if v_c_d is not None or v_r_d is not None or dv_c_d is not None:
            self.command(v_c_d, v_r_d, dv_c_d)
        ref = self._ref
        if self._frozen:
            vc = np.zeros(6)
            vr = np.zeros_like(self._cmd_vr)
            dvc = np.zeros(6)
        else:
            vc, vr, dvc = self._cmd_vc, self._cmd_vr, self._cmd_dvc
        vx, vy, vz, wx, wy, wz = vc.tolist()
        px, py, pz = np.asarray(ref.p_c_d, dtype=float).tolist()
        ref.p_c_d = np.array([px + vx * dt, py + vy * dt, pz + vz * dt])
        # q_c^d ← normalise(exp(½ ω dt) ⋆ q_c^d)
        hdt = 0.5 * dt
        hx, hy, hz = hdt * wx, hdt * wy, hdt * wz
        nh = math.sqrt(hx * hx + hy * hy + hz * hz)
        sc = math.sin(nh) / nh if nh > 1e-12 else 1.0 - nh * nh / 6.0
        a0, a1, a2, a3 = math.cos(nh), hx * sc, hy * sc, hz * sc
        b0, b1, b2, b3 = np.asarray(ref.q_c_d, dtype=float).tolist()
        c0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
        c1 = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
        c2 = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
        c3 = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
        nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3)
        ref.q_c_d = np.array([c0 / nc, c1 / nc, c2 / nc, c3 / nc])
        # relative positions carried with the object rotation: ṗ_r^d = v_r^d + ω_c^d × p_r^d
        P = np.asarray(ref.p_r_d, dtype=float)
        if self._carry:
            rows_v = vr.tolist()
            rows_p = P.tolist()
            for rv, (x, y, z) in zip(rows_v, rows_p, strict=True):
                rv[0] += wy * z - wz * y
                rv[1] += wz * x - wx * z
                rv[2] += wx * y - wy * x
            vr_eff = np.array(rows_v).reshape(vr.shape)
        else:
            vr_eff = vr.copy()
        ref.p_r_d = P + vr_eff[:, :3] * dt
        wr = vr[:, 3:]
        if wr.any():
            if self._c is not None:
                Rn = quat.to_matrix(quat.mul(np.broadcast_to(ref.q_c_d, self._c[1:].shape),
                                             quat.conj(self._c[1:])))
                wr = np.einsum("kji,kj->ki", Rn, wr)  # R_{k+1}ᵀ ω_r
            ref.q_r_d = quat.normalize(quat.mul(quat.exp(0.5 * dt * wr), ref.q_r_d))
        ref.v_c_d = vc.copy()
        ref.dv_c_d = dvc.copy()
        ref.v_r_d = vr_eff
        return ref
