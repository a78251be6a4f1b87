"""The team controller: both subtasks at once, from observations to joint torques (Sec. II-D).

One control step (``TeamController.step``), per robot i and pair k (world frame, SI):

1. Task-space dynamics (``dynamics``): Λ_i = (J_i M_q,i⁻¹ J_iᵀ)⁻¹,
   μ_i = Λ_i(J_i M_q,i⁻¹ b_i − J̇_i q̇_i) (J̇ q̇ from the change of J between steps).
2. Subtask state (``subtasks``): x_c = f_c(x) (10), x_r = f_r(x) (13); offsets r_i, grasp map
   W_i, M_c = Σ W_iᵀ Λ_i W_i; v_c = J_c v = M_c⁻¹ Σ W_iᵀ Λ_i v_i (consistent J_c,
   docs/controller.md, care item 1); v_r = J_r v (14).
3. Laws (``impedance``): h_c^cmd = M_c v̇_c^d − D_c(v_c − v_c^d) − h_c^K (20, 21) and
   h_r^cmd = −D_r(v_r − v_r^d) − h_r^K (24, 25), restoring signs.
4. Team wrench h = μ + J_cᵀ h_c^cmd + J_rᵀ h_r^cmd (+ velocity terms), J_cᵀ = M W M_c⁻¹. Projected
   back, h_c = Wᵀh = c_c + g_c + h_c^cmd (20) and h_r = (J_r^#M)ᵀ h = c_r + g_r + h_r^cmd (24),
   where c_c + g_c = Wᵀ(μ + M Ẇ v_c), Ẇ_i v_c = [ω_c × ṙ_i; 0], ṙ_i = ω_i × r_i (``centripetal``);
   the terms in J_r^#M v_r are added with ``Gains.subtask_coriolis``.
5. Torques τ_i = J_iᵀ h_i + N_i (b_i + τ_ns,i), N_i the dynamically consistent null-space
   projector, τ_ns = −k_ns(q − q_ns) − d_ns q̇ the stiffness-oriented posture (Sec. IV-A).

The controller never uses the object's dynamics: the object acts through h^m, which the
impedance absorbs (M_c is the team's own inertia, so no force feedback is needed in (20)).
Measured wrenches are mapped as h_c^m = Wᵀ h^m (external) and h_r^m = (J_r^#M)ᵀ h^m (internal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from host.controller import quaternion as quat
from host.controller import subtasks as st
from host.controller.dynamics import TaskDynamics, task_dynamics
from host.controller.errors import ControllerError, GainError, NotLatchedError
from host.controller.friction import FrictionCompensation, FrictionState
from host.controller.grasp import (  # noqa: F401 - the grasp pieces, one import for users
    LoadCompensation,
    SqueezeSensing,
    closing_pattern,
    moment_preload,
    relative_rotation_target,
    squeeze_moments,
    squeeze_pattern,
    squeeze_set_point,
)
from host.controller.impedance import SubtaskEnergy
from host.controller.integral import CooperativeIntegral
from host.controller.reference import ReferenceIntegrator, SubtaskReference
from host.controller.subtasks import (
    Grasp,
    J_c_consistent_blocks,
    f_c,
    f_r,
    grasp_from_poses,
    grasp_map,
)
from host.team.interface import TeamObservation

__all__ = ["Gains", "SubtaskReference", "ReferenceIntegrator", "ControlOutput",
           "TeamController"]

_I6 = np.eye(6)
_I3 = np.eye(3)
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_SKEWT = np.zeros((3, 9))  # (w @ _SKEWT).reshape(3, 3) = S(w)ᵀ, so x @ S(w)ᵀ = w × x
for _i, _j, _k in [(0, 1, 2), (1, 2, 0), (2, 0, 1)]:
    _SKEWT[_i, 3 * _k + _j] = -1.0  # S(w)[j, k] = −w_i, so S(w)ᵀ[k, j] = −w_i
    _SKEWT[_i, 3 * _j + _k] = 1.0
_EPS93 = np.zeros((9, 3))  # (a ⊗ b) @ _EPS93 = a × b
for _i, _j, _k in [(0, 1, 2), (1, 2, 0), (2, 0, 1)]:
    _EPS93[3 * _j + _k, _i] = 1.0
    _EPS93[3 * _k + _j, _i] = -1.0
_NSKEW = -quat.skew(np.eye(3)).reshape(3, 9)  # r @ _NSKEW = vec −S(r) (row-major)


def _error_tensor() -> np.ndarray:
    """T with (a ⋆ b* ⋆ c*)_l = Σ_jkm T[16j + 4k + m, l] a_j b_k c_m.   (64, 4)"""
    P = quat._P  # (a ⋆ b)_i = Σ_jk P_ijk a_j b_k
    t = np.einsum("lim,ijk,k,m->jkml", P, P, _CONJ, _CONJ)
    return np.ascontiguousarray(t.reshape(64, 4))


_T64 = _error_tensor()
_T64D = _T64 * np.array([2.0, 1.0, 1.0, 1.0])  # -> [2Δη, Δε] (doubling is exact)

try:  # the gufuncs behind np.linalg.inv/solve, without the per-call wrapper cost (~2–4 µs)
    from numpy.linalg import _umath_linalg as _ul

    def _inv(a: np.ndarray) -> np.ndarray:
        return _ul.inv(a, signature="d->d")

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _ul.solve(a, b, signature="dd->d")
except ImportError:  # pragma: no cover - other numpy layouts
    _inv = np.linalg.inv
    _solve = np.linalg.solve


def _cross_rows2(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Row-wise A_k × B_k.   (K, 3), (K, 3) -> (K, 3)"""
    return (A[:, :, None] * B[:, None, :]).reshape(-1, 9) @ _EPS93


def _vec(value: object, n: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise GainError(name, value, f"{n} finite non-negative numbers")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class Gains:
    """Controller gains (the paper's Sec. IV-A defaults), validated on construction."""

    # cooperative damping D_c, diagonal [N s/m ×3, N m s/rad ×3]
    D_c: tuple[float, ...] = (200.0, 200.0, 200.0, 5.0, 5.0, 5.0)
    k_c: float = 500.0  # cooperative translational stiffness [N/m]
    kappa_c: float = 15.0  # cooperative rotational stiffness κ_c [N m/rad]
    # relative damping D_r, diagonal, per pair [N s/m ×3, N m s/rad ×3]
    D_r: tuple[float, ...] = (300.0, 300.0, 300.0, 5.0, 5.0, 5.0)
    k_r: float = 500.0  # relative translational stiffness [N/m]
    # relative rotational stiffness κ_r [N m/rad]: the paper leaves it. The hard-finger
    # relative orientation is all that holds a point-contact pad's orientation to the object's
    # (its rolling resistance is ≈ 3 mN m): at 15 N m/rad a 2 kg object's lift-off pitched the
    # two pads of an N = 2 grasp by ±43 mrad and the formation, which follows the pads'
    # orientations (13), turned the object by 0.052 rad; 50 N m/rad holds them to ±13 mrad
    # (damping ratio ≈ 1 with the wrist's rotational inertia and D_r's 5 N m s/rad).
    kappa_r: float = 50.0
    k_ns: float = 10.0  # null-space posture stiffness [N m/rad]
    d_ns: float = 2.0  # null-space posture damping [N m s/rad]
    inertia_damping: float = 1e-6  # λ added to J M_q⁻¹ Jᵀ before inverting [1/kg, 1/(kg m²)]
    jdot_compensation: bool = True  # compensate −Λ J̇ q̇ (J̇ from consecutive observations)
    # compensate the subtask velocity terms of c_c, c_r that remain after the joint-space bias
    # and J̇q̇: the centripetal M Ẇ v_c (cheap; it keeps a turning team's formation), and with
    # subtask_coriolis also −J_cᵀ Ẇᵀ M x and −M J_r^#M J̇_r x (x = J_r^#M v_r), products of
    # rotation rates and relative velocities (≲ 0.01 N at the paper's speeds) that cost about a
    # fifth of a step: off by default.
    centripetal: bool = True
    subtask_coriolis: bool = False
    centroid_weights: str = "inertia"  # weights w_i of (10): "uniform" (paper, 1/N) or "inertia"
    # integral action on the cooperative pose error, h_c^I = −K_I ∫ e_c dt added to (20)
    # (host.controller.integral; not in the paper): K_I [N/(m s) ×3, N m/(rad s) ×3] (all 0:
    # off), the bound on |h_c^I| per axis [N ×3, N m ×3] and the error band it integrates in
    # [m, rad]
    integral_k_i: tuple[float, ...] = (1000.0, 1000.0, 1000.0, 10.0, 10.0, 10.0)
    integral_limit: tuple[float, ...] = (5.0, 5.0, 5.0, 0.5, 0.5, 0.5)
    integral_band: tuple[float, float] = (0.005, 0.05)
    # the share ρ of the Routh bound D_j k_j / λ_max(M_c) that the integral gain keeps: K_I
    # is scheduled down to ρ D k / λ_max every step where the team's inertia asks (in the
    # experiments' held poses at every N in translation; host.controller.integral, "Stability")
    integral_routh_share: float = 0.3

    def __post_init__(self) -> None:
        object.__setattr__(self, "D_c", _vec(self.D_c, 6, "Gains.D_c"))
        object.__setattr__(self, "D_r", _vec(self.D_r, 6, "Gains.D_r"))
        object.__setattr__(self, "integral_k_i", _vec(self.integral_k_i, 6,
                                                      "Gains.integral_k_i"))
        object.__setattr__(self, "integral_limit", _vec(self.integral_limit, 6,
                                                        "Gains.integral_limit"))
        object.__setattr__(self, "integral_band", _vec(self.integral_band, 2,
                                                       "Gains.integral_band"))
        for name in ("k_c", "kappa_c", "k_r", "kappa_r", "k_ns", "d_ns", "inertia_damping"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise GainError(f"Gains.{name}", v, "a finite number >= 0")
        r = self.integral_routh_share
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0 < r <= 1:
            raise GainError("Gains.integral_routh_share", r, "a number in (0, 1]")
        if self.inertia_damping > 1e-2:
            raise GainError("Gains.inertia_damping", self.inertia_damping, "in [0, 1e-2]")
        if self.centroid_weights not in ("uniform", "inertia"):
            raise GainError("Gains.centroid_weights", self.centroid_weights,
                            "'uniform' or 'inertia'")
        for name in ("jdot_compensation", "centripetal", "subtask_coriolis"):
            if not isinstance(getattr(self, name), bool):
                raise GainError(f"Gains.{name}", getattr(self, name), "True or False")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


class _Lazy(NamedTuple):
    """What the wrench maps and energies need, captured at the step (no aliasing)."""

    r: np.ndarray  # r_i (N, 3)
    G: np.ndarray  # Λ_i [W_i | [−S(ṙ_i); 0] | v_i | a_i] (N, 6, 11)
    Mci: np.ndarray  # M_c⁻¹ (6, 6)
    Sp: np.ndarray  # S(r_k,k+1) (N−1, 3, 3)
    h_m: np.ndarray  # (N, 6)
    A: np.ndarray  # Λ_i⁻¹ = J M_q⁻¹ Jᵀ + λI (N, 6, 6)
    v: np.ndarray  # (N, 6)
    dq_c: tuple[float, float, float, float]  # Δq_c
    dq_r: np.ndarray  # [2Δη, Δε] of Δq_r (N−1, 4)
    quat: np.ndarray  # end-effector orientations (N, 4)
    z: np.ndarray  # h − Λ J M_q⁻¹ y (N, 6)
    X: np.ndarray  # M_q⁻¹ Jᵀ (N, 7, 6)
    y: np.ndarray  # b + τ_ns (N, 7)
    dqn: np.ndarray  # q − q_ns (N, 7)
    gains: Gains


class _Dyn(NamedTuple):
    """Step 1 of :meth:`TeamController.step`: the task-space dynamics."""

    Jt: np.ndarray  # Jᵀ (N, 7, 6)
    X: np.ndarray  # M_q⁻¹ Jᵀ (N, 7, 6)
    A: np.ndarray  # Λ_i⁻¹ = J M_q⁻¹ Jᵀ + λI (N, 6, 6)
    y: np.ndarray  # b + τ_ns (N, 7)
    dqn: np.ndarray  # q − q_ns (N, 7)


class _Sub(NamedTuple):
    """Step 2 of :meth:`TeamController.step`: the subtask state."""

    r: np.ndarray  # r_i (N, 3)
    cq: tuple[float, float, float, float]  # q_c as floats
    q_c: np.ndarray  # (4,)
    p_c: np.ndarray  # (3,)
    p_r: np.ndarray  # (N−1, 3)
    Sp: np.ndarray  # S(r_k,k+1) (N−1, 3, 3)
    G: np.ndarray  # Λ_i [W_i | [−S(ṙ_i); 0] | v_i | a_i] (N, 6, 11)
    Mc: np.ndarray  # M_c (6, 6)
    Mci: np.ndarray  # M_c⁻¹ (6, 6)
    v_c: np.ndarray  # J_c v (6,)
    v_r: np.ndarray  # J_r v (N−1, 6)


class ControlOutput:
    """Everything one control step computed (world frame, SI).

    The torques and subtask states are computed in the step. The team wrench ``h``, the wrench
    maps (12), (16) of the control and measured wrenches (``h_c``, ``h_r``, ``h_c_m``,
    ``h_r_m``), ``q_r`` and the ``energy`` are not needed for the torques; they are evaluated
    on first access (all together about a third of a step) from arrays captured at the step.

    Attributes (eager):
        tau: joint torques [N m]                                   # (N, 7)
        p_c, q_c: x_c of (10) [m], wxyz                             # (3,), (4,)
        v_c: cooperative twist J_c v [m/s; rad/s]                   # (6,)
        p_r: x_r positions of (13) [m] (pair layout)                # (N−1, 3)
        v_r: relative twists J_r v (14)                             # (N−1, 6)
        e_c: cooperative pose error [Δp_c; 2Δη Δε_c] (≈ rotation vector)   # (6,)
        e_r: relative pose errors [Δp_r; R_{k+1} 2Δη Δε_r]                 # (N−1, 6)
        M_c: team inertia locked to the object, WᵀMW                # (6, 6)
        r: contact offsets r_i in {w} [m]                           # (N, 3)
    Attributes (lazy):
        h: team control wrench of (1)/(2), incl. μ [N; N m] # (N, 6);
        q_r: x_r orientations q_k+1⁻¹ ⋆ q_k of (13), wxyz # (N−1, 4);
        h_c = Wᵀ h (12) # (6,); h_r = (J_r^#M)ᵀ h (16) # (N−1, 6);
        h_c_m = Wᵀ h^m, the measured external wrench on the object frame # (6,);
        h_r_m = (J_r^#M)ᵀ h^m, the measured internal wrenches # (N−1, 6); energy.
    """

    __slots__ = ("tau", "_h", "p_c", "q_c", "v_c", "p_r", "v_r", "e_c", "e_r", "M_c",
                 "r", "_lazy", "_maps", "_energy", "_W")

    def __init__(self, tau: np.ndarray, p_c: np.ndarray, q_c: np.ndarray,
                 v_c: np.ndarray, p_r: np.ndarray, v_r: np.ndarray,
                 e_c: np.ndarray, e_r: np.ndarray, M_c: np.ndarray, r: np.ndarray,
                 lazy: _Lazy) -> None:
        self.tau, self.p_c, self.q_c, self.v_c = tau, p_c, q_c, v_c
        self._h: np.ndarray | None = None
        self.p_r, self.v_r, self.e_c, self.e_r = p_r, v_r, e_c, e_r
        self.M_c, self.r = M_c, r
        self._lazy = lazy
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._energy: SubtaskEnergy | None = None
        self._W: np.ndarray | None = None

    def _grasp_maps(self) -> np.ndarray:
        """W_i = [[I, −S(r_i)], [0, I]] as used in the step   # (N, 6, 6)"""
        if self._W is None:
            r = self._lazy.r
            n = r.shape[0]
            W = np.zeros((n, 6, 6))
            W[:, :3, :3] = _I3
            W[:, 3:, 3:] = _I3
            W[:, :3, 3:] = (r @ _NSKEW).reshape(n, 3, 3)
            self._W = W
        return self._W

    @property
    def x_c(self) -> np.ndarray:
        """[p_c; q_c]   # (7,)"""
        return np.concatenate([self.p_c, self.q_c])

    @property
    def h(self) -> np.ndarray:
        """The team control wrench of (1)/(2), incl. μ [N; N m]   # (N, 6) (on access)"""
        if self._h is None:
            z = self._lazy
            JMi_y = z.X.transpose(0, 2, 1) @ z.y[:, :, None]  # J M_q⁻¹ y   (N, 6, 1)
            self._h = z.z + _solve(z.A, JMi_y)[:, :, 0]
        return self._h

    @property
    def q_r(self) -> np.ndarray:
        """x_r orientations q_k+1⁻¹ ⋆ q_k of (13), wxyz   # (N−1, 4) (computed on access)"""
        q = self._lazy.quat
        return quat.mul_fast(q[1:] * _CONJ, q[:-1])

    @property
    def x_r(self) -> np.ndarray:
        """[p_r; q_r] per pair   # (N−1, 7)"""
        return np.concatenate([self.p_r, self.q_r], axis=1)

    def _wrench_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if self._maps is None:
            z = self._lazy
            H = np.stack([self.h, z.h_m])  # (2, N, 6)
            Wt = self._grasp_maps().transpose(0, 2, 1)
            HC = (Wt @ H[:, :, :, None]).sum(axis=1)[:, :, 0]  # (2, 6) = Wᵀ h
            LW = z.G[:, :, :6]  # Λ_i W_i
            b = H - (LW @ (HC @ z.Mci.T)[:, None, :, None])[:, :, :, 0]  # J_rᵀ h_r
            HR = np.empty((2, H.shape[1] - 1, 6))
            np.cumsum(b[:, :-1, :3], axis=1, out=HR[:, :, :3])
            HR[:, :, 3:] = b[:, :-1, 3:] + (z.Sp @ HR[:, :, :3, None])[:, :, :, 0]
            np.cumsum(HR[:, :, 3:], axis=1, out=HR[:, :, 3:])
            self._maps = (HC, HR)
        return self._maps

    @property
    def h_c(self) -> np.ndarray:
        return self._wrench_maps()[0][0]

    @property
    def h_r(self) -> np.ndarray:
        return self._wrench_maps()[1][0]

    @property
    def h_c_m(self) -> np.ndarray:
        if self._maps is not None:
            return self._maps[0][1]
        # Wᵀ h^m alone (the load feedforward reads it every period): W_iᵀ [f; t] = [f; t + r × f]
        z = self._lazy
        f = z.h_m[:, :3]
        out = np.empty(6)
        out[:3] = f.sum(axis=0)
        out[3:] = (z.h_m[:, 3:] + _cross_rows2(z.r, f)).sum(axis=0)
        return out

    @property
    def h_r_m(self) -> np.ndarray:
        return self._wrench_maps()[1][1]

    @property
    def energy(self) -> SubtaskEnergy:
        if self._energy is None:
            z = self._lazy
            g = z.gains
            dp_c, dp_r, v = self.e_c[:3], self.e_r[:, :3], z.v
            _, e1, e2, e3 = z.dq_c
            self._energy = SubtaskEnergy(
                potential_c=float(0.5 * g.k_c * (dp_c @ dp_c)
                                  + 2.0 * g.kappa_c * (e1 * e1 + e2 * e2 + e3 * e3)),
                potential_r=float(0.5 * g.k_r * (dp_r * dp_r).sum()
                                  + 2.0 * g.kappa_r * (z.dq_r[:, 1:] ** 2).sum()),
                kinetic=float(0.5 * (v * z.G[:, :, 9]).sum()),  # ½ Σ v_iᵀ Λ_i v_i
                posture=float(0.5 * g.k_ns * (z.dqn * z.dqn).sum()),
            )
        return self._energy


@dataclass
class _State:
    grasp: Grasp
    q_ns: np.ndarray  # (N, 7)
    J_prev: np.ndarray | None = None
    t_prev: float | None = None


class TeamController:
    """Cooperative (20)–(21) and relative (24)–(25) impedance control of N robots.

    Usage: ``ctl = TeamController(n, Gains()); ref = ctl.latch(obs);
    integ = ctl.integrator(ref); out = ctl.step(obs, integ.step(dt, v_c_d))``.
    """

    def __init__(self, n_robots: int, gains: Gains | None = None,
                 friction: FrictionCompensation | None = None) -> None:
        if not isinstance(n_robots, int) or n_robots < 2:
            raise GainError("n_robots", n_robots, "an integer >= 2")
        self.n = n_robots
        #: identified joint friction added to τ (host.controller.friction); None: off
        self.friction = friction if friction is not None and friction.active else None
        #: its state (identified coefficients, the gate of the measured q̇); kept across
        #: grasps: the friction is the joints', not the grasp's
        self.friction_state = (FrictionState(self.friction, n_robots)
                               if self.friction is not None else None)
        self._dt = 0.0  # the period of the current step [s] (0 at the first)
        self.gains = gains if gains is not None else Gains()
        self._s: _State | None = None
        g = self.gains
        #: integral action on the cooperative pose error (host.controller.integral); None: off
        integral = CooperativeIntegral(g.integral_k_i, g.integral_limit, g.integral_band)
        self.integral = integral if integral.active else None
        #: ρ D_j k_j per axis: the integral gain's ceiling is this over λ_max of M_c's block
        self._ki_num = g.integral_routh_share * np.asarray(g.D_c) * np.array(
            [g.k_c] * 3 + [g.kappa_c] * 3)
        self._damp = g.inertia_damping * _I6
        # gains of all subtasks (row 0 cooperative, rows 1.. pairs) as [−D | −K]   (N, 12)
        self._nDK = -np.array([list(g.D_c) + [g.k_c] * 3 + [g.kappa_c] * 3]
                              + [list(g.D_r) + [g.k_r] * 3 + [g.kappa_r] * 3] * (n_robots - 1))
        self._workspace()

    def _workspace(self) -> None:
        """Buffers reused by every step, and views of them made once (at N ≤ 16 making a view
        costs about as much as a small numpy operation). Nothing the step returns or captures
        for its lazy outputs is one of these buffers (or it is copied)."""
        n, m = self.n, self.n - 1
        # pose input [q_i ⊗ q_i | q_i | p_i] of the quadratic forms (``_pose_tensor``)
        qin = np.zeros((n, 1, 23))
        self._qin = qin
        self._qin_qq = qin[:, 0, :16].reshape(n, 4, 4)
        self._qin_q = qin[:, 0, 16:20]
        self._qin_p = qin[:, 0, 20:]
        self._q_col, self._q_row = self._qin_q[:, :, None], self._qin_q[:, None, :]
        self._qa, self._qb = self._qin_q[:-1, :, None, None], self._qin_q[1:, None, None, :]
        pose = np.zeros((n, 1, 22))  # [r | p − R(u)ᵒr_i,i+1 | P(p − r) | vec −S(r) | u]
        self._pose = pose
        self._r = pose[:, 0, :3]
        self._r_row = pose[:, :, :3]  # (N, 1, 3)
        self._pe = pose[:-1, 0, 3:6]
        self._pc_terms = pose[:, 0, 6:9]
        self._ones = np.ones(n)
        self._nS = pose[:, 0, 9:18].reshape(n, 3, 3)
        self._u = pose[:, 0, 18:]
        self._u0 = pose[0, 0, 18:]
        # right-hand sides solved with Λ_i⁻¹ (N, 6, 11): [W_i | [−S(ṙ_i); 0] | v_i | a_i],
        # W_i = [[I, −S(r_i)], [0, I]]; the identity blocks are set here once
        B = np.zeros((n, 6, 11))
        B[:, :3, :3] = _I3
        B[:, 3:, 3:6] = _I3
        self._B = B
        self._BWt = B.reshape(6 * n, 11)[:, :6].T  # stacked Wᵀ   (6, 6N)
        self._Ba = B[:, :, 10:]  # a_i   (N, 6, 1)
        self._Bv = B[:, :, 9]  # v_i
        self._Bdr = B[:, :3, 6:9]  # −S(ṙ_i)
        self._Sm = B[:, :3, 3:6]  # −S(r_i)
        self._Sm1, self._Sm0 = self._Sm[1:], self._Sm[:-1]
        self._W = B[:, :, :6]
        self._wr = np.zeros((n, 3, 3))  # ω_i r_iᵀ
        self._wrT = self._wr.transpose(0, 2, 1)
        self._jr = np.zeros((m, 6))  # [S(r_k,k+1) ω_k; 0]
        self._jr_lin = self._jr[:, :3, None]
        # [v_s − v_s^d | e_s] per subtask (row 0 cooperative, rows 1.. pairs), gains applied,
        # and the command wrenches −D e_v − h^K
        VE = np.zeros((n, 12))
        self._VE = VE
        self._VE_v = (VE[0, :6], VE[1:, :6])
        self._VE_p = (VE[0, 6:9], VE[1:, 6:9])
        self._VE_rc = VE[0, 9:]
        self._VE_rr = VE[1:, 9:]
        self._VE_e = VE[:, 6:]
        DK = np.zeros((n, 12))
        self._DK, self._DK_v, self._DK_e = DK, DK[:, :6], DK[:, 6:]
        H = np.zeros((n, 6))
        self._H, self._H0, self._Hr, self._Hr_f = H, H[0], H[1:], H[1:, :3, None]
        self._t3 = np.zeros((m, 3, 1))  # S(r_k,k+1) f_k
        self._t3_0 = self._t3[:, :, 0]
        self._x = np.zeros(11)  # [M_c⁻¹ h_c^cmd | ω_c | 0 | 1], the coefficients of z
        self._x[10] = 1.0
        self._x6, self._xw = self._x[:6], self._x[6:9]
        z = np.zeros((n, 6))
        self._zb, self._z_top, self._z_bot = z, z[:-1], z[1:]
        self._z_top_t, self._z3 = z[:-1, 3:], z[:, :, None]
        self._zc = np.zeros((n, 6))  # last row stays 0 (subtask_coriolis)
        self._zt: np.ndarray = np.zeros(0)  # zeros of τ's size (finiteness test)

    # ------------------------------------------------------------------ latch
    @property
    def latched(self) -> bool:
        return self._s is not None

    @property
    def grasp(self) -> Grasp:
        if self._s is None:
            raise NotLatchedError("TeamController: latch(obs) before asking for the grasp")
        return self._s.grasp

    @property
    def q_ns(self) -> np.ndarray:
        """Null-space posture set point [rad] # (N, 7) (latched; may be reassigned)."""
        if self._s is None:
            raise NotLatchedError("TeamController: latch(obs) first")
        return self._s.q_ns

    @q_ns.setter
    def q_ns(self, value: np.ndarray) -> None:
        if self._s is None:
            raise NotLatchedError("TeamController: latch(obs) first")
        v = np.asarray(value, dtype=float)
        if v.shape != self._s.q_ns.shape:
            raise GainError("q_ns", v.shape, f"shape {self._s.q_ns.shape}")
        self._s.q_ns = v.copy()

    def latch(self, obs: TeamObservation, p_o: np.ndarray | None = None,
              q_o: np.ndarray | None = None) -> SubtaskReference:
        """Latch the grasp from the current poses (x_o = x_c) and return the hold reference.

        Stores ᵒr_i and c_i (``subtasks.grasp_from_poses``), the weights of (10)
        (``Gains.centroid_weights``: "uniform" 1/N as in the paper, or "inertia": matrix weights
        P_i for p_c, the translational blocks of the consistent J_c at latch, so that relative
        motions do not move p_c; the orientation average stays uniform), and the posture
        q_ns = q. p_o defaults to the centroid of the contacts, q_o to the world orientation.
        The returned reference holds x_c^d = x_c, x_r^d = x_r with zero velocities.
        """
        obs.validate()
        if obs.n_robots != self.n:
            raise GainError("obs.n_robots", obs.n_robots, f"{self.n} (TeamController.n)")
        w = np.full(self.n, 1.0 / self.n)
        po = obs.p.mean(axis=0) if p_o is None else p_o
        P = None
        if self.gains.centroid_weights == "inertia":
            # P_i = the translational blocks of J_c = (WᵀMW)⁻¹WᵀM at latch, so that p_c moves
            # like the translational part of v_c = J_c v (Σ P_i = I since J_c W = I)
            td = task_dynamics(obs.J, obs.Mq, self.gains.inertia_damping)
            g0 = grasp_from_poses(obs.p, obs.quat, po, q_o, w)
            r0 = np.einsum("ij,nj->ni", quat.to_matrix(quat.mul(obs.quat[0], g0.c[0])), g0.r_o)
            P = J_c_consistent_blocks(td.Lam, grasp_map(r0))[:, :3, :3]
            P = P + (np.eye(3) - P.sum(axis=0)) / self.n  # exact Σ P_i = I after rounding
        grasp = grasp_from_poses(obs.p, obs.quat, po, q_o, w, P)
        self._s = _State(grasp=grasp, q_ns=np.array(obs.q, dtype=float))
        if self.integral is not None:
            self.integral.reset()
        self._c_right = quat.right_matrix(grasp.c)  # (N, 4, 4): u_i = q_i ⋆ c_i = R4(c_i) q_i
        self._w = grasp.weights.copy()
        self._P = None if grasp.P is None else grasp.P.copy()
        self._Ph = None if grasp.P is None else np.concatenate(list(grasp.P), axis=1)  # (3, 3N)
        self._r_o = grasp.r_o.copy()
        self._Tq = self._pose_tensor(grasp)
        p_c, q_c = f_c(obs.p, obs.quat, grasp)
        p_r, q_r = f_r(obs.p, obs.quat, grasp)
        m = self.n - 1
        return SubtaskReference(p_c_d=p_c, q_c_d=q_c, v_c_d=np.zeros(6), dv_c_d=np.zeros(6),
                                p_r_d=np.zeros((m, 3)), q_r_d=q_r, v_r_d=np.zeros((m, 6)))

    def integrator(self, ref: SubtaskReference, carry_relative: bool = True) -> ReferenceIntegrator:
        """A :class:`ReferenceIntegrator` starting at ``ref`` that knows this grasp."""
        return ReferenceIntegrator(ref, c=self.grasp.c, carry_relative=carry_relative)

    @staticmethod
    def _pose_tensor(grasp: Grasp) -> np.ndarray:
        """Per-robot linear maps of [q_i ⊗ q_i | q_i | p_i] (q_i unit, wxyz) to
        [r_i | p_i − R(u_i) ᵒr_i,i+1 | P_i (p_i − r_i) | vec −S(r_i) | u_i] with u_i = q_i ⋆ c_i,
        r_i = R(u_i) ᵒr_i, ᵒr_i,i+1 = ᵒr_i − ᵒr_i+1 (ᵒr_N = 0) and P_i the weights of p_c
        (w_i I when uniform).   -> (N, 23, 22)

        R(u) is the quadratic form ``quat._T16`` of u = R4(c_i) q, so R(u_i) is the quadratic
        form kron(R4(c_i), R4(c_i))ᵀ T16 of q_i (exact for unit quaternions, as T16 is).
        """
        n = grasp.n
        C = quat.right_matrix(grasp.c)  # (N, 4, 4)
        r_pair = grasp.r_o.copy()
        r_pair[:-1] -= grasp.r_o[1:]
        P = grasp.position_weights
        T = np.zeros((n, 23, 22))
        for i in range(n):
            K = (np.kron(C[i], C[i]).T @ quat._T16).reshape(16, 3, 3)  # vec R(u_i) of q ⊗ q
            Kr = K @ grasp.r_o[i]  # r_i   (16, 3)
            T[i, :16, :3] = Kr
            T[i, :16, 3:6] = -(K @ r_pair[i])
            T[i, 20:, 3:6] = _I3
            T[i, :16, 6:9] = -(Kr @ P[i].T)
            T[i, 20:, 6:9] = P[i].T
            T[i, :16, 9:18] = Kr @ _NSKEW
            T[i, 16:20, 18:] = C[i].T
        return T

    # ------------------------------------------------------------------- step
    def step(self, obs: TeamObservation, ref: SubtaskReference) -> ControlOutput:
        """One control step: observation + reference -> joint torques and subtask quantities.

        Written for speed: batched over the robot axis (no per-robot Python loops) and with
        few numpy calls, since at small N their fixed cost is the step's cost. The pose terms
        come from one product with per-robot quadratic forms fixed at latch
        (``_pose_tensor``); everything Λ_i acts on is solved in one call,
        Λ_i [W_i | [−S(ṙ_i); 0] | v_i | a_i] = solve(Λ_i⁻¹, ·), so Λ_i itself is not formed;
        the buffers are reused (``_workspace``). The maths is that of ``dynamics``,
        ``subtasks`` and ``impedance`` (tested equal). Raises ControllerError if the torques
        are not finite.
        """
        s = self._s
        if s is None:
            raise NotLatchedError("TeamController.step: call latch(obs) first")
        dt = self._dt = obs.t - s.t_prev if s.t_prev is not None else 0.0
        dyn = self._task_dynamics(obs, s)
        sub = self._subtask_state(obs, dyn)
        d, dq_r = self._laws(ref, sub)
        if self.integral is not None:  # h_c^I from the integral so far, then this error in
            # the gain within ρ of the Routh bound of the current inertia (integral.py)
            lam = (np.linalg.eigvalsh(sub.Mc[:3, :3])[-1],
                   np.linalg.eigvalsh(sub.Mc[3:, 3:])[-1])
            self.integral.schedule(self._ki_num / np.repeat(np.maximum(lam, 1e-9), 3))
            self._H0 += self.integral.wrench
            self.integral.update(self._VE_e[0], dt)
        z = self._team_wrench(ref, obs, dyn, sub)
        tau = self._torques(obs, dyn, z, sub, ref)
        Ee = self._VE_e.copy()
        lazy = tuple.__new__(_Lazy, (sub.r, sub.G, sub.Mci, sub.Sp, obs.h_m.copy(), dyn.A,
                                     obs.v.copy(), d, dq_r, obs.quat.copy(), z.copy(), dyn.X,
                                     dyn.y, dyn.dqn, self.gains))
        return ControlOutput(tau, sub.p_c, sub.q_c, sub.v_c, sub.p_r, sub.v_r, Ee[0], Ee[1:],
                             sub.Mc, sub.r, lazy)

    def _task_dynamics(self, obs: TeamObservation, s: _State) -> _Dyn:
        """Step 1, task-space dynamics: Λ_i⁻¹ = J M_q⁻¹ Jᵀ + λI, and the task acceleration
        a = J M_q⁻¹ (b − y) − J̇ q̇ (into the a_i column of the right-hand sides) with
        y = b + τ_ns: the posture torque goes through the null space, τ = Jᵀh + N y = Jᵀ z + y
        with z = h − Λ J M⁻¹ y (z = Λ a + …)."""
        g = self.gains
        J, dq = obs.J, obs.dq
        Jt = J.transpose(0, 2, 1)
        X = _solve(obs.Mq, Jt)  # M_q⁻¹ Jᵀ (N, 7, 6)
        A = J @ X  # J M_q⁻¹ Jᵀ   (N, 6, 6)
        if g.inertia_damping:
            A += self._damp
        dqn = obs.q - s.q_ns
        by = g.k_ns * dqn
        by += g.d_ns * dq  # b − y = k_ns (q − q_ns) + d_ns q̇
        y = obs.bias - by
        a = self._Ba
        np.matmul(X.transpose(0, 2, 1), by[:, :, None], out=a)  # J M_q⁻¹ (b − y)   (N, 6, 1)
        if (g.jdot_compensation and s.J_prev is not None and s.t_prev is not None
                and obs.t > s.t_prev):
            a -= ((J - s.J_prev) @ dq[:, :, None]) * (1.0 / (obs.t - s.t_prev))
        s.J_prev = J.copy()
        s.t_prev = obs.t
        return _Dyn(Jt, X, A, y, dqn)

    def _subtask_state(self, obs: TeamObservation, dyn: _Dyn) -> _Sub:
        """Step 2, the subtask state: f_c (10), f_r (13), W, M_c, v_c = J_c v, v_r = J_r v
        (14), and Λ_i applied to every right-hand side at once (G)."""
        g = self.gains
        n = self.n
        v = obs.v
        self._qin_q[...] = obs.quat
        self._qin_p[...] = obs.p
        np.multiply(self._q_col, self._q_row, out=self._qin_qq)  # q_i ⊗ q_i
        np.matmul(self._qin, self._Tq, out=self._pose)
        r = self._r.copy()  # r_i = R(u_i) ᵒr_i   (N, 3)
        u = self._u  # u_i = q_i ⋆ c_i
        Q0, Q1, Q2, Q3 = (np.copysign(self._w, u @ self._u0) @ u).tolist()  # Σ w_i s_i u_i
        nq = 1.0 / math.sqrt(Q0 * Q0 + Q1 * Q1 + Q2 * Q2 + Q3 * Q3)  # (hemisphere, §5.5)
        cq = (Q0 * nq, Q1 * nq, Q2 * nq, Q3 * nq)
        q_c = np.array(cq)
        p_c = self._ones @ self._pc_terms  # Σ P_i (p_i − r_i)
        p_r = self._pe - obs.p[1:]  # p_k − p_k+1 − R(u_k) ᵒr_k,k+1

        self._Sm[...] = self._nS  # −S(r_i), the off-diagonal block of W_i
        Sp = self._Sm1 - self._Sm0  # S(r_k,k+1) with r_k,k+1 = r_k − r_k+1 (so J_r W = 0)
        w = v[:, 3:, None]  # ω_i   (N, 3, 1)
        if g.centripetal or g.subtask_coriolis:
            # −S(ṙ_i) = ω_i r_iᵀ − r_i ω_iᵀ (ṙ_i = ω_i × r_i): Λ_i [−S(ṙ_i) ω_c; 0] is the
            # M Ẇ v_c term (Ẇ_i v_c = [ω_c × ṙ_i; 0])
            np.multiply(w, self._r_row, out=self._wr)
            np.subtract(self._wr, self._wrT, out=self._Bdr)
        self._Bv[...] = v
        G = _solve(dyn.A, self._B)  # Λ_i [W_i | [−S(ṙ_i); 0] | v_i | a_i]   (N, 6, 11)
        McB = self._BWt @ G.reshape(6 * n, 11)  # Σ W_iᵀ (·): [M_c | … | Σ WᵀΛv | …]   (6, 11)
        Mc = McB[:, :6]
        Mci = _inv(Mc)
        v_c = Mci @ McB[:, 9]  # J_c v, J_c = (WᵀMW)⁻¹WᵀM
        np.matmul(Sp, w[:-1], out=self._jr_lin)
        v_r = v[:-1] - v[1:]
        v_r += self._jr  # + [S(r_k,k+1) ω_k; 0]
        return _Sub(r, cq, q_c, p_c, p_r, Sp, G, Mc, Mci, v_c, v_r)

    def _laws(self, ref: SubtaskReference, sub: _Sub
              ) -> tuple[tuple[float, float, float, float], np.ndarray]:
        """Step 3, the laws (20)-(21), (24)-(25) with restoring signs, into −D e_v − h^K for
        all subtasks (row 0 cooperative, rows 1.. pairs). World-frame errors:
        Δq_c = q_c ⋆ q_c^d*, and R_k+1 ∘ Δq_r,k = q_k ⋆ q_r,k^d* ⋆ q_k+1* (Δq_r,k =
        q_r,k ⋆ q_r,k^d* in {c_k+1}, rotated to {w}); only 2ΔηΔε and ‖Δε‖ are used, which do
        not depend on the quaternions' signs. Returns Δq_c and [2Δη, Δε] of Δq_r."""
        n = self.n
        V0, V1 = self._VE_v
        np.subtract(sub.v_c, ref.v_c_d, out=V0)
        np.subtract(sub.v_r, ref.v_r_d, out=V1)
        E0, E1 = self._VE_p
        np.subtract(sub.p_c, ref.p_c_d, out=E0)
        np.subtract(sub.p_r, ref.p_r_d, out=E1)
        c0, c1, c2, c3 = sub.cq
        qcd = ref.q_c_d
        b0, b1, b2, b3 = (qcd.tolist() if type(qcd) is np.ndarray
                          else np.asarray(qcd, dtype=float).tolist())
        d0 = c0 * b0 + c1 * b1 + c2 * b2 + c3 * b3  # q_c ⋆ q_c^d*
        d1 = -c0 * b1 + c1 * b0 - c2 * b3 + c3 * b2
        d2 = -c0 * b2 + c1 * b3 + c2 * b0 - c3 * b1
        d3 = -c0 * b3 - c1 * b2 + c2 * b1 + c3 * b0
        self._VE_rc[...] = (2.0 * d0 * d1, 2.0 * d0 * d2, 2.0 * d0 * d3)
        qrd = np.asarray(ref.q_r_d)
        dq_r = (self._qa * qrd[:, None, :, None] * self._qb).reshape(n - 1, 64) @ _T64D
        np.multiply(dq_r[:, :1], dq_r[:, 1:], out=self._VE_rr)  # 2ΔηΔε   (dq_r: [2Δη, Δε])
        np.multiply(self._nDK, self._VE, out=self._DK)
        np.add(self._DK_v, self._DK_e, out=self._H)  # −D e_v − h^K for all subtasks   (N, 6)
        return (d0, d1, d2, d3), dq_r

    def _team_wrench(self, ref: SubtaskReference, obs: TeamObservation, dyn: _Dyn,
                     sub: _Sub) -> np.ndarray:
        """Step 4, the team wrench h = μ + c_s + J_cᵀ h_c^cmd + J_rᵀ h_r^cmd (J_cᵀ =
        M W M_c⁻¹), with h_c^cmd = M_c v̇_c^d + H_0 and c_s the subtask velocity terms: M Ẇ v_c,
        and with ``subtask_coriolis`` −J_cᵀ Ẇᵀ M x and −M J_r^#M J̇_r x (x = v − W v_c =
        J_r^#M v_r). Returns z = Λ a + Λ W M_c⁻¹ h_c^cmd + Λ [ω_c × ṙ; 0] + J_rᵀ h_r^cmd =
        G x + J_rᵀ h_r^cmd (N, 6), a buffer of the workspace."""
        g = self.gains
        x = self._x
        np.matmul(sub.Mci, self._H0, out=self._x6)
        self._x6 += ref.dv_c_d  # M_c⁻¹ h_c^cmd = v̇_c^d + M_c⁻¹ H_0
        if g.centripetal or g.subtask_coriolis:
            self._xw[...] = sub.v_c[3:]
        z = self._zb
        np.matmul(sub.G, x, out=z)
        if g.subtask_coriolis:
            self._coriolis(obs.v, sub.v_c, sub.G, dyn.A, sub.Mci, x, z)
        hr = self._Hr  # J_rᵀ h_r: robot k gets A_kᵀ h_r,k − h_r,k−1, A_kᵀ[f; t] = [f; t − S f]
        self._z_top += hr
        np.matmul(sub.Sp, self._Hr_f, out=self._t3)
        self._z_top_t -= self._t3_0
        self._z_bot -= hr
        return z

    def _torques(self, obs: TeamObservation, dyn: _Dyn, z: np.ndarray, sub: _Sub,
                 ref: SubtaskReference) -> np.ndarray:
        """Step 5, the torques τ = Jᵀ h + N (b + τ_ns) = Jᵀ z + y, N y = y − Jᵀ Λ J M_q⁻¹ y,
        plus the identified joint friction, led by the reference's joint velocity
        q̇_ref,i = J_i^# W_i v_c^d = M_q⁻¹ J_iᵀ Λ_i W_i v_c^d (the dynamically consistent
        inverse; Λ_i W_i is already in G); raises ControllerError if they are not finite."""
        tau = (dyn.Jt @ self._z3)[:, :, 0] + dyn.y
        if self.friction is not None and self.friction_state is not None:
            dq_ref = None
            v_d = np.asarray(ref.v_c_d, dtype=float)
            if self.friction.reference:
                hw = sub.G[:, :, :6] @ v_d  # Λ_i W_i v_c^d
                dq_ref = (dyn.X @ hw[:, :, None])[:, :, 0]
            moving = bool(np.any(v_d != 0.0))
            tau_fb = None
            if self.friction.adapt_rate > 0:  # the cooperative feedback's joint torques
                hfb = sub.G[:, :, :6] @ (sub.Mci @ self._H0)  # Λ_i W_i M_c⁻¹ H_0
                tau_fb = (dyn.Jt @ hfb[:, :, None])[:, :, 0]
            tau = tau + self.friction_state.torque(obs.dq, dq_ref, moving, self._dt, tau_fb)
        zt = self._zt
        if zt.shape[0] != tau.size:
            zt = self._zt = np.zeros(tau.size)
        if not math.isfinite(tau.reshape(-1) @ zt):  # 0·τ is NaN iff some τ is not finite
            raise ControllerError("TeamController.step: joint torques are not finite "
                                  "(check the observation: J, M_q, bias)")
        return tau

    def _coriolis(self, v: np.ndarray, v_c: np.ndarray, G: np.ndarray, A: np.ndarray,
                  Mci: np.ndarray, x: np.ndarray, z: np.ndarray) -> None:
        """The second-order subtask terms (``Gains.subtask_coriolis``) −J_cᵀ Ẇᵀ M x_v and
        −M J_r^#M J̇_r x_v, x_v = v − W v_c (the non-rigid part of the team twist),
        ṙ_i = ω_i × r_i: updates x[:6] (M_c⁻¹ h_c^cmd) and z = G x (N, 6) in place."""
        Lam = _inv(A)
        LW = G[:, :, :6]
        rdot = (self._Sm @ v[:, 3:, None])[:, :, 0]  # ω_i × r_i   (N, 3)
        xv = v - (self._W @ v_c)  # (N, 6)
        Mx = (Lam @ xv[:, :, None])[:, :, 0]
        zf = _cross_rows2(rdot[:-1] - rdot[1:], xv[:-1, 3:])  # J̇_r x_v, pair layout (N−1, 3)
        zc = self._zc
        np.cumsum(zf[::-1], axis=0, out=zc[-2::-1, :3])  # J_r zc = J̇_r x_v, zc_N = 0
        dh = (LW.transpose(0, 2, 1) @ zc[:, :, None]).sum(axis=0)[:, 0]
        dh[3:] -= _cross_rows2(rdot, Mx[:, :3]).sum(axis=0)  # −Ẇᵀ M x_v
        dm = Mci @ dh
        x[:6] += dm
        z += (LW @ dm) - (Lam @ zc[:, :, None])[:, :, 0]

    # ------------------------------------------------------------ diagnostics
    def sampled_data_margin(self, obs: TeamObservation, dt: float) -> dict[str, float]:
        """dt · λ_max(M_s⁻¹ D_s) for both subtasks (dense; a diagnostic, not for the loop).

        The damping of a subtask with inertia M_s, applied with a zero-order hold of period dt,
        is well damped for values ≪ 1 and unstable above 2. The relative inertia includes the
        lever r_k,k+1 × ω_k of (14), so it is small when wrists are light and contacts far apart.
        """
        td = self.task_dynamics(obs)
        r = st.offsets_world(obs.quat, self.grasp)
        W = st.grasp_map(r)
        Mc = st.cooperative_inertia(td.Lam, W)
        Jr = st.J_r_dense(st.pair_offsets(r))
        T = Jr @ st.block_diag(np.linalg.inv(td.Lam)) @ Jr.T
        Dr = np.tile(np.array(self.gains.D_r), self.n - 1)
        coop = np.linalg.eigvals(np.linalg.solve(Mc, np.diag(self.gains.D_c))).real.max()
        rel = np.linalg.eigvals(T * Dr[None, :]).real.max()
        return {"cooperative": float(dt * coop), "relative": float(dt * rel)}

    def task_dynamics(self, obs: TeamObservation) -> TaskDynamics:
        """Λ_i etc. for ``obs`` with this controller's damping (not used by ``step``)."""
        return task_dynamics(obs.J, obs.Mq, self.gains.inertia_damping)
