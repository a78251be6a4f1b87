"""Subtask coordinates, Jacobians and wrench maps for a team of N robots (paper Sec. II-A–C).

Layout. Team twists and wrenches are per-robot arrays: v # (N, 6) = [ṗ_i; ω_i], h # (N, 6) =
[f_i; t_i], world frame. Their stacked 6N vectors of the paper's (2) are ``v.reshape(-1)``. The
relative subtask uses the paper's pair layout (13)–(14): N − 1 pairs (k, k+1), k = 0 … N−2,
v_r # (N−1, 6) = [ṗ_k − ṗ_{k+1} + S(r_k,k+1) ω_k ; ω_k − ω_{k+1}].

Grasp. At latch time the object frame {o} is chosen (x_o = x_c) and each robot's grasp is stored:
the offset ᵒr_i = R_oᵀ (p_i − p_o) in {o} and the relative orientation c_i = q_i⁻¹ ⋆ q_o, so that
q_i ⋆ c_i = q_o while the grasp holds (the paper's ᵒδq_i = c_i).

Coordinates (where the paper writes R_o we use each robot's own estimate of the object's
orientation, u_i = q_i ⋆ c_i; equal to R_o while the grasp holds):
- f_c (10): p_c = Σ w_i (p_i − R(u_i) ᵒr_i), q_c = normalise(Σ w_i s_i u_i), s_i = ±1 bringing
  all u_i into one hemisphere (docs/controller.md, care item 5). The paper's weights are w_i = 1/N;
  optionally the translational weights are matrices P_i (Σ P_i = I), see ``Grasp.P``.
- f_r (13): p_r,k = p_k − p_{k+1} − R(u_k) ᵒr_k,k+1, ᵒr_k,k+1 = ᵒr_k − ᵒr_{k+1};
  q_r,k = q_{k+1}⁻¹ ⋆ q_k (expressed in {c_{k+1}}).
With this reading (14) is the exact Jacobian of (13) everywhere (its rotational rows give the
world-frame relative angular velocity; the quaternion q_r,k moves with R_{k+1}ᵀ(ω_k − ω_{k+1})),
and the translational rows of (11) are the exact Jacobian of p_c.

Decomposition (docs/controller.md, care item 1). With the paper's J_c (11) and J_r (14) the
condition (15) does not hold when the offsets are non-zero (see :func:`coupling`). We use the grasp
map W (6N × 6), v_i = W_i v_o, W_i = [[I, −S(r_i)], [0, I]], and the inertia-weighted cooperative
Jacobian J_c = (WᵀMW)⁻¹WᵀM. Then J_c W = I, J_c^#M = W, h_c = Wᵀh (12), M_c = WᵀMW, and (15) holds
exactly because J_r W = 0 (J_r built with r_k,k+1 = r_k − r_{k+1}).

Cost. Nothing here forms a dense 6N × 6N matrix except the ``*_dense`` helpers kept for tests:
WᵀMW = Σ W_iᵀ M_i W_i, and J_r M⁻¹ J_rᵀ is block-tridiagonal (solved by
:func:`block_tridiag_solve`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.controller import quaternion as quat
from host.controller.errors import ControllerError

__all__ = [
    "Grasp", "grasp_from_poses", "object_estimates", "offsets_world", "f_c", "f_r",
    "jacobian_fc", "J_c_paper", "J_c_paper_blocks", "J_c_consistent_blocks", "J_r_dense",
    "J_s_dense", "blocks_to_dense", "block_diag", "grasp_map", "grasp_map_dense",
    "weighted_pinv", "cooperative_inertia", "apply_J_r", "apply_J_rT", "jr_minv_jrt",
    "block_tridiag_solve", "cooperative_wrench", "relative_wrench", "relative_wrench_consistent",
    "coupling", "pair_offsets",
]


@dataclass(frozen=True)
class Grasp:
    """The latched grasp (constant while the object is held).

    Attributes:
        r_o: offsets ᵒr_i of each contact from the object origin, in {o} [m]   # (N, 3)
        c: relative orientations c_i = q_i⁻¹ ⋆ q_o, wxyz                        # (N, 4)
        weights: w_i ≥ 0, Σ w_i = 1 (1/N in the paper's (10))                   # (N,)
        P: translational weights P_i with Σ P_i = I, or None for w_i I          # (N, 3, 3)
    """

    r_o: np.ndarray
    c: np.ndarray
    weights: np.ndarray
    P: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.r_o.shape[0])

    @property
    def position_weights(self) -> np.ndarray:
        """The weights of p_c in (10) as matrices: P_i, or w_i I without them   # (N, 3, 3)"""
        return self.weights[:, None, None] * np.eye(3) if self.P is None else self.P

    @property
    def r_pair_o(self) -> np.ndarray:
        """ᵒr_k,k+1 = ᵒr_k − ᵒr_{k+1} [m]   # (N−1, 3)"""
        return self.r_o[:-1] - self.r_o[1:]


def grasp_from_poses(p: np.ndarray, q: np.ndarray, p_o: np.ndarray | None = None,
                     q_o: np.ndarray | None = None,
                     weights: np.ndarray | None = None,
                     P: np.ndarray | None = None) -> Grasp:
    """Latch a grasp from the end-effector poses (x_o = x_c at latch: p_c = p_o for any
    weights, since every robot then sees the object where it is).

    p # (N, 3) [m], q # (N, 4) wxyz. p_o defaults to the weighted centroid Σ w_i p_i; q_o to
    the world orientation (identity). P # (N, 3, 3): optional matrix weights of p_c (Σ P_i = I).
    """
    p = np.asarray(p, dtype=float)
    q = quat.normalize(np.asarray(q, dtype=float))
    n = p.shape[0]
    if n < 2:
        raise ControllerError(f"grasp: N = {n} robots; allowed: N >= 2")
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (n,) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
        raise ControllerError(f"grasp: weights = {w!r}; allowed: (N,) non-negative, summing to 1")
    po = w @ p if p_o is None else np.asarray(p_o, dtype=float)
    qo = quat.IDENTITY.copy() if q_o is None else quat.normalize(np.asarray(q_o, dtype=float))
    Ro = quat.to_matrix(qo)
    r_o = (p - po) @ Ro  # rows: R_oᵀ (p_i − p_o)
    c = quat.mul(quat.conj(q), np.broadcast_to(qo, q.shape))
    if P is not None:
        P = np.asarray(P, dtype=float)
        if P.shape != (n, 3, 3) or not np.allclose(P.sum(axis=0), np.eye(3), atol=1e-9):
            raise ControllerError(f"grasp: P has shape {P.shape}; allowed: (N, 3, 3) summing "
                                  "to the identity")
    return Grasp(r_o=r_o, c=c, weights=w, P=P)


def object_estimates(q: np.ndarray, grasp: Grasp) -> np.ndarray:
    """u_i = q_i ⋆ c_i, each robot's estimate of the object orientation.  (N, 4) -> (N, 4)"""
    return quat.mul_fast(np.asarray(q, dtype=float), grasp.c)


def offsets_world(q: np.ndarray, grasp: Grasp) -> np.ndarray:
    """r_i = R(u_i) ᵒr_i, the contact offsets in {w} [m].   (N, 4) -> (N, 3)"""
    R = quat.matrix_fast(object_estimates(q, grasp))
    return np.einsum("nij,nj->ni", R, grasp.r_o)


def pair_offsets(r: np.ndarray) -> np.ndarray:
    """r_k,k+1 = r_k − r_{k+1} [m], the pair offsets that make J_r W = 0.  (N, 3) -> (N−1, 3)"""
    return r[:-1] - r[1:]


def f_c(p: np.ndarray, q: np.ndarray, grasp: Grasp) -> tuple[np.ndarray, np.ndarray]:
    """Cooperative coordinates x_c = (p_c, q_c), paper (10).   -> (3,), (4,)"""
    u = object_estimates(q, grasp)
    R = quat.matrix_fast(u)
    w = grasp.weights
    e = p - np.einsum("nij,nj->ni", R, grasp.r_o)
    p_c = w @ e if grasp.P is None else np.einsum("nij,nj->i", grasp.P, e)
    q_c = quat.average(u, w)
    return p_c, q_c


def f_r(p: np.ndarray, q: np.ndarray, grasp: Grasp) -> tuple[np.ndarray, np.ndarray]:
    """Relative coordinates x_r in the pair layout of (13).   -> (N−1, 3) [m], (N−1, 4)"""
    u = object_estimates(q, grasp)
    R = quat.matrix_fast(u[:-1])
    p_r = p[:-1] - p[1:] - np.einsum("kij,kj->ki", R, grasp.r_pair_o)
    q_r = quat.mul_fast(quat.conj(q[1:]), q[:-1])
    return p_r, q_r


def jacobian_fc(p: np.ndarray, q: np.ndarray, grasp: Grasp) -> np.ndarray:
    """The exact Jacobian ∂f_c/∂x of (10) (v_c = J v at any pose, rigid or not).  -> (6, 6N)

    Translational rows: w_i [I, S(r_i)] (the paper's (11) with w_i = 1/N). Rotational rows:
    ω_c = Σ A_i ω_i with A_i = w_i s_i (a_i I − S(b_i)) / ‖Σ w_j s_j u_j‖ where
    (a_i, b_i) = u_i ⋆ q_c*; at a rigid grasp (all u_i = q_c) A_i = w_i I as in (11).
    """
    n = grasp.n
    u = object_estimates(q, grasp)
    w = grasp.weights
    s = np.where(u @ u[0] < 0.0, -1.0, 1.0)
    Q = (w * s) @ u
    nq = np.linalg.norm(Q)
    qc = Q / nq
    rel = quat.mul(u, np.broadcast_to(quat.conj(qc), u.shape))  # (N, 4)
    A = (w * s / nq)[:, None, None] * (rel[:, 0, None, None] * np.eye(3) - quat.skew(rel[:, 1:]))
    r = np.einsum("nij,nj->ni", quat.matrix_fast(u), grasp.r_o)
    P = grasp.position_weights
    J = np.zeros((6, 6 * n))
    for i in range(n):
        J[:3, 6 * i:6 * i + 3] = P[i]
        J[:3, 6 * i + 3:6 * i + 6] = P[i] @ quat.skew(r[i])
        J[3:, 6 * i + 3:6 * i + 6] = A[i]
    return J


def J_c_paper_blocks(r: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Blocks B_i of the paper's J_c (11) = [B_1 … B_N], B_i = w_i [[I, S(r_i)], [0, I]].

    r # (N, 3) [m] -> (N, 6, 6)
    """
    n = r.shape[0]
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=float)
    B = np.zeros((n, 6, 6))
    B[:, :3, :3] = np.eye(3)
    B[:, 3:, 3:] = np.eye(3)
    B[:, :3, 3:] = quat.skew(r)
    return B * w[:, None, None]


def J_c_paper(r: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The paper's cooperative Jacobian (11), dense.   r # (N, 3) -> (6, 6N)"""
    return blocks_to_dense(J_c_paper_blocks(r, weights))


def grasp_map(r: np.ndarray) -> np.ndarray:
    """Per-robot rigid-grasp maps W_i = [[I, −S(r_i)], [0, I]] (v_i = W_i v_o).

    r # (N, 3) [m] -> (N, 6, 6)
    """
    n = r.shape[0]
    W = np.zeros((n, 6, 6))
    W[:, :3, :3] = np.eye(3)
    W[:, 3:, 3:] = np.eye(3)
    W[:, :3, 3:] = -quat.skew(r)
    return W


def grasp_map_dense(r: np.ndarray) -> np.ndarray:
    """W stacked, (6N, 6)."""
    return grasp_map(r).reshape(-1, 6)


def cooperative_inertia(Lam: np.ndarray, W: np.ndarray) -> np.ndarray:
    """M_c = WᵀMW = Σ W_iᵀ M_i W_i [kg, kg m, kg m²], the team's inertia locked to the object.

    Lam # (N, 6, 6), W # (N, 6, 6) -> (6, 6)
    """
    return np.einsum("nji,njk->ik", W, Lam @ W)


def J_c_consistent_blocks(Lam: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Blocks of the consistent J_c = (WᵀMW)⁻¹WᵀM: B_i = M_c⁻¹ W_iᵀ M_i.   -> (N, 6, 6)"""
    Mc = cooperative_inertia(Lam, W)
    WtM = np.swapaxes(W, 1, 2) @ Lam
    return np.linalg.solve(Mc[None], WtM)


def blocks_to_dense(B: np.ndarray) -> np.ndarray:
    """[B_1 … B_N] from (N, a, b) blocks -> (a, N b)."""
    return np.concatenate(list(B), axis=1)


def block_diag(M: np.ndarray) -> np.ndarray:
    """blockdiag(M_1, …, M_N) of (2), dense; for tests only.  (N, 6, 6) -> (6N, 6N)"""
    n, a, _ = M.shape
    out = np.zeros((n * a, n * a))
    for i in range(n):
        out[a * i:a * (i + 1), a * i:a * (i + 1)] = M[i]
    return out


def J_r_dense(r_pair: np.ndarray) -> np.ndarray:
    """The relative Jacobian (14), dense.   r_pair # (N−1, 3) -> (6(N−1), 6N)"""
    m = r_pair.shape[0]
    J = np.zeros((6 * m, 6 * (m + 1)))
    for k in range(m):
        J[6 * k:6 * k + 6, 6 * k:6 * k + 6] = np.eye(6)
        J[6 * k:6 * k + 3, 6 * k + 3:6 * k + 6] = quat.skew(r_pair[k])
        J[6 * k:6 * k + 6, 6 * k + 6:6 * k + 12] = -np.eye(6)
    return J


def J_s_dense(J_c: np.ndarray, J_r: np.ndarray) -> np.ndarray:
    """J_s = [J_c; J_r], (6N, 6N) (square: 6 + 6(N−1) rows)."""
    return np.vstack([J_c, J_r])


def weighted_pinv(J: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Inertia-weighted pseudoinverse (7): J^#M = M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹ (dense, for tests)."""
    MiJt = np.linalg.solve(M, J.T)
    return MiJt @ np.linalg.inv(J @ MiJt)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b.   (K, 3), (K, 3) -> (K, 3)"""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def apply_J_r(v: np.ndarray, r_pair: np.ndarray) -> np.ndarray:
    """v_r = J_r v (14), pair layout.   v # (N, 6), r_pair # (N−1, 3) -> (N−1, 6)"""
    d = v[:-1] - v[1:]
    d[:, :3] += _cross(r_pair, v[:-1, 3:])
    return d


def apply_J_rT(h_r: np.ndarray, r_pair: np.ndarray) -> np.ndarray:
    """J_rᵀ h_r, the team wrench of a relative-subtask wrench.  (N−1, 6) -> (N, 6)

    Robot k gets A_kᵀ h_r,k − h_r,k−1 with A_kᵀ [f; t] = [f; t − r_k,k+1 × f].
    """
    m = h_r.shape[0]
    out = np.zeros((m + 1, 6))
    out[:-1] = h_r
    out[:-1, 3:] -= _cross(r_pair, h_r[:, :3])
    out[1:] -= h_r
    return out


def jr_minv_jrt(Minv: np.ndarray, r_pair: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The block-tridiagonal J_r M⁻¹ J_rᵀ: diagonal and super-diagonal blocks.

    Minv # (N, 6, 6) (M_i⁻¹), r_pair # (N−1, 3) -> D # (N−1, 6, 6), U # (N−2, 6, 6);
    the sub-diagonal blocks are U_kᵀ (the matrix is symmetric).
    T_kk = A_k M_k⁻¹ A_kᵀ + M_{k+1}⁻¹,  T_k,k+1 = −M_{k+1}⁻¹ A_{k+1}ᵀ.
    """
    m = r_pair.shape[0]
    A = np.zeros((m, 6, 6))
    A[:, :3, :3] = np.eye(3)
    A[:, 3:, 3:] = np.eye(3)
    A[:, :3, 3:] = quat.skew(r_pair)
    At = np.swapaxes(A, 1, 2)
    D = A @ Minv[:-1] @ At + Minv[1:]
    U = -Minv[1:-1] @ At[1:]
    return D, U


def block_tridiag_solve(D: np.ndarray, U: np.ndarray, L: np.ndarray | None,
                        b: np.ndarray) -> np.ndarray:
    """Solve a block-tridiagonal system by block Thomas elimination (no pivoting across blocks).

    D # (m, s, s) diagonal, U # (m−1, s, s) super-diagonal, L # (m−1, s, s) sub-diagonal
    (None: L_k = U_kᵀ, the symmetric case), b # (m, s) or (m, s, c). Cost O(m s³).
    Stable for the symmetric positive-definite J_r M⁻¹ J_rᵀ (Schur complements stay SPD).
    """
    m = D.shape[0]
    vec = b.ndim == 2
    bb = b[..., None] if vec else b
    if L is None:
        L = np.swapaxes(U, 1, 2)
    Cp = np.empty_like(U)
    dp = np.empty_like(bb, dtype=float)
    piv = D[0]
    for k in range(m):
        if k > 0:
            piv = D[k] - L[k - 1] @ Cp[k - 1]
            rhs = bb[k] - L[k - 1] @ dp[k - 1]
        else:
            rhs = bb[0]
        if k < m - 1:
            sol = np.linalg.solve(piv, np.concatenate([U[k], rhs], axis=1))
            Cp[k] = sol[:, :U.shape[2]]
            dp[k] = sol[:, U.shape[2]:]
        else:
            dp[k] = np.linalg.solve(piv, rhs)
    x = np.empty_like(dp)
    x[-1] = dp[-1]
    for k in range(m - 2, -1, -1):
        x[k] = dp[k] - Cp[k] @ x[k + 1]
    return x[..., 0] if vec else x


def cooperative_wrench(h: np.ndarray, W: np.ndarray) -> np.ndarray:
    """h_c = (J_c^#M)ᵀ h = Wᵀ h (12, consistent): the resultant wrench about the object origin.

    h # (N, 6) or (K, N, 6), W # (N, 6, 6) -> (6,) or (K, 6)
    """
    return np.einsum("nji,...nj->...i", W, h)


def relative_wrench(h: np.ndarray, Minv: np.ndarray, r_pair: np.ndarray) -> np.ndarray:
    """h_r = (J_r^#M)ᵀ h = (J_r M⁻¹ J_rᵀ)⁻¹ J_r M⁻¹ h (16), by the block-tridiagonal solve.

    Valid for any J_c (it is the definition). h # (N, 6), Minv # (N, 6, 6) -> (N−1, 6)
    """
    D, U = jr_minv_jrt(Minv, r_pair)
    rhs = apply_J_r(np.einsum("nij,nj->ni", Minv, h), r_pair)
    return block_tridiag_solve(D, U, None, rhs)


def relative_wrench_consistent(h: np.ndarray, h_c: np.ndarray, LamW: np.ndarray,
                               Mc_inv: np.ndarray, r_pair: np.ndarray) -> np.ndarray:
    """h_r of (16) for the consistent decomposition, without any solve (O(N) cumulative sums).

    With J_s⁻¹ = [W, J_r^#M] we have h = J_cᵀ h_c + J_rᵀ h_r, so J_rᵀ h_r = h − M W M_c⁻¹ h_c
    =: b, and J_rᵀ is block lower-bidiagonal: f_k = Σ_{j≤k} b_j^f,
    t_k = Σ_{j≤k} (b_j^t + r_j,j+1 × f_j). Equal to :func:`relative_wrench` (tested).
    h # (..., N, 6), h_c # (..., 6), LamW = Λ_i W_i # (N, 6, 6) -> (..., N−1, 6)
    """
    y = h_c @ Mc_inv.T  # (..., 6) = M_c⁻¹ h_c
    b = h - np.einsum("nij,...j->...ni", LamW, y)  # (..., N, 6)
    f = np.cumsum(b[..., :-1, :3], axis=-2)
    rxf = np.cross(r_pair, f)
    t = np.cumsum(b[..., :-1, 3:] + rxf, axis=-2)
    return np.concatenate([f, t], axis=-1)


def coupling(Minv: np.ndarray, Jc_blocks: np.ndarray, r_pair: np.ndarray) -> np.ndarray:
    """The inertia-weighted coupling of (15): C = (J_c^#M)ᵀ M J_r^#M  # (6, 6(N−1)).

    C = (J_c M⁻¹ J_cᵀ)⁻¹ (J_c M⁻¹ J_rᵀ) (J_r M⁻¹ J_rᵀ)⁻¹, computed blockwise (O(N)).
    Zero iff the cooperative and relative subtask dynamics are decoupled. For the paper's
    J_c (11) (``J_c_paper_blocks``) it is not zero when r_i ≠ 0; for the consistent
    J_c = (WᵀMW)⁻¹WᵀM (``J_c_consistent_blocks``) it is zero to rounding.
    Minv # (N, 6, 6), Jc_blocks # (N, 6, 6), r_pair # (N−1, 3).
    """
    BMi = Jc_blocks @ Minv  # (N, 6, 6): B_i M_i⁻¹
    JcMJc = np.einsum("nij,nkj->ik", BMi, Jc_blocks)
    m = r_pair.shape[0]
    A = np.zeros((m, 6, 6))
    A[:, :3, :3] = np.eye(3)
    A[:, 3:, 3:] = np.eye(3)
    A[:, :3, 3:] = quat.skew(r_pair)
    X = BMi[:-1] @ np.swapaxes(A, 1, 2) - BMi[1:]  # (N−1, 6, 6): block k of J_c M⁻¹ J_rᵀ
    D, U = jr_minv_jrt(Minv, r_pair)
    Y = block_tridiag_solve(D, U, None, np.swapaxes(X, 1, 2))  # T⁻¹ Xᵀ, (N−1, 6, 6)
    C = np.linalg.solve(JcMJc, np.concatenate(list(np.swapaxes(Y, 1, 2)), axis=1))
    return C
