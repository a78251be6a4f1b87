"""Human ↔ team mappings (paper Sec. III): forward (26)–(30), backward (31)–(32), thimbles.

Frames and signs: everything in {w} unless named; fingertip forces are forces ON the fingertip
(from the virtual object), as the measured h^m are wrenches ON the end effectors (from the
object), so "the same" force is felt on both sides.

Forward mapping. The M tracked fingertips x_j^h hold a virtual object, the minimum sphere
enclosing them (centre c, radius r_vo). Its twist v_vo = [ċ; ω_vo] with ċ the velocity of the
centre and ω_vo the hand frame's angular velocity when tracked, else the least-squares rigid
rotation of the fingertips about c; two points (or collinear points) carry no rotation about
their line (docs/controller.md, care item 6): the minimum-norm solution has none. Then
    v_c^d = v_vo                                   (26), (29)
    v_r^d = s_d ṙ_vo J_r n̂,  s_d = r_o / r_vo      (30)
with ṙ_vo the SIGNED rate of the virtual-object radius (docs/controller.md, care item 3: (28)'s max
of norms has no sign, and opening/closing must command opposite motions), n̂_i the unit vector from
the object centre to end effector i (stacked with zero rotation), so J_r n̂ = [n̂_k − n̂_k+1; 0]
per pair. Opening the hand (ṙ_vo > 0) moves every end effector outward along its normal at s_d ṙ_vo.

Backward mapping (31) with a dimensionally consistent (32) (docs/controller.md, care item 7), for
any N ≥ 2, M ≥ 2:
    f^h = s_h (G_h^† h_c^m + N_Gh ξ),  ξ_j = σ ρ̂_j,  σ = (1/N) (J_r n̂)ᵀ h_r^m
G_h (6 × 3M) is the grasp matrix of the fingertips on the virtual object (point contacts,
ρ_j = x_j^h − c), G_h^† its pseudoinverse (the paper's J_c^hᵀ), N_Gh = I − G_h^† G_h the
projector onto internal forces. σ [N] is the mean internal force along the robots' normals
(positive = squeeze: the object pushes the end effectors outward); it is rendered as the same
force pushing each fingertip outward from the virtual-object centre, projected onto the
internal forces of the human grasp. For M = 2 this gives equal and opposite fingertip forces.
The paper's (32), (1/6(N−1)) s_h J_r^hᵀ (I₆ ⊗ 1) h_r^m, sums torques with forces and scales
with the number of pairs; the σ form keeps newtons and does not depend on N.

Thimble mapping (Sec. IV-A, docs/controller.md, care item 4): in each thimble's frame {t} (z from
the platform into the finger pad), ᵗf = R_tᵀ f, α = atan(ᵗf_x / ᵗf_z), β = atan(ᵗf_y / ᵗf_z), d =
s_h k_t ‖ᵗf‖ (s_h = 4.7/30, k_t = 2 mm/N), then the device's limits: combined tilt √(α² + β²) ≤
tilt_max (scaled radially, as pi_thimble.limits does) and d ∈ [0, d_max]. A force that does not
press (ᵗf_z ≤ 0) cannot be rendered: the platform stays level with d = 0. Apply s_h once: keep the
backward mapping's s_h = 1 when the thimble mapping scales.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from host.controller.errors import ControllerError
from host.controller.quaternion import skew

__all__ = [
    "VirtualObject", "circumsphere", "min_enclosing_sphere", "virtual_object_twist",
    "human_relative_velocities", "normals", "ForwardCommand", "forward_mapping",
    "fingertip_grasp_matrix", "BackwardForces", "internal_force", "internal_force_load_free",
    "backward_mapping",
    "ThimbleLimits", "ThimblePose", "thimble_mapping", "thimble_commands", "S_H", "K_T",
]

S_H = 4.7 / 30.0  # the paper's force scaling s_h
K_T = 0.002  # fingertip compliance k_t [m/N] (2 mm/N)
_MAX_POINTS = 8  # exact minimum sphere by enumeration of supports (a hand has ≤ 5 fingertips)


@dataclass(frozen=True)
class VirtualObject:
    """The minimum sphere around the fingertips."""

    centre: np.ndarray  # c [m]   # (3,)
    radius: float  # r_vo [m]
    support: tuple[int, ...]  # indices of the fingertips on the sphere (2 to 4 of them)


def circumsphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The smallest sphere through 1–4 affinely independent points (centre in their hull's
    affine span).   (k, 3) -> centre (3,), radius [m]"""
    p0 = points[0]
    if points.shape[0] == 1:
        return p0.copy(), 0.0
    if points.shape[0] == 2:  # the midpoint: the diametral sphere (no solve needed)
        c = 0.5 * (p0 + points[1])
        return c, float(np.linalg.norm(p0 - c))
    D = points[1:] - p0  # (k−1, 3)
    G = D @ D.T
    rhs = 0.5 * np.sum(D * D, axis=1)
    lam = np.linalg.lstsq(G, rhs, rcond=None)[0]
    c = p0 + lam @ D
    return c, float(np.linalg.norm(points[0] - c))


def min_enclosing_sphere(points: np.ndarray, tol: float = 1e-9) -> VirtualObject:
    """Exact minimum enclosing sphere of M ≤ 8 points (enumerates supports of 2–4 points;
    M = 2 gives the midpoint).   points # (M, 3) [m]"""
    P = np.asarray(points, dtype=float)
    m = P.shape[0]
    if P.ndim != 2 or P.shape[1] != 3 or m < 2:
        raise ControllerError(f"fingertips have shape {P.shape}; allowed: (M, 3) with M >= 2")
    if m > _MAX_POINTS:
        raise ControllerError(f"fingertips: M = {m}; allowed: 2 <= M <= {_MAX_POINTS}")
    if not np.all(np.isfinite(P)):
        raise ControllerError("fingertips contain NaN or inf; allowed: finite positions [m]")
    if m == 2:  # two fingertips: the sphere on their midpoint
        c, r = circumsphere(P)
        return VirtualObject(centre=c, radius=r, support=(0, 1))
    best: VirtualObject | None = None
    scale = max(1.0, float(np.abs(P).max()))
    for k in (2, 3, 4):
        for idx in itertools.combinations(range(m), k):
            c, r = circumsphere(P[list(idx)])
            if best is not None and r >= best.radius:
                continue
            sub = P[list(idx)]
            if np.any(np.abs(np.linalg.norm(sub - c, axis=1) - r) > 1e-7 * scale):
                continue  # degenerate support (points not on one sphere through its span)
            if np.all(np.linalg.norm(P - c, axis=1) <= r + tol * scale):
                best = VirtualObject(centre=c, radius=r, support=idx)
        if best is not None and k == 2 and m == 2:
            break
    assert best is not None  # the diametral pair of the farthest points always fits for M=2
    return best


def virtual_object_twist(points: np.ndarray, velocities: np.ndarray,
                         hand_omega: np.ndarray | None = None,
                         vo: VirtualObject | None = None,
                         ) -> tuple[np.ndarray, float, VirtualObject]:
    """v_vo = [ċ; ω_vo] (26) and the signed radius rate ṙ_vo (docs/controller.md, care item 3).

    ċ and ṙ_vo are the derivatives of the centre and radius of the sphere through the current
    support points (central differences of :func:`circumsphere`, exact for a smooth motion).
    ω_vo = hand_omega if given (a tracked hand frame), else the least-squares rotation
    ω = (Σ ‖ρ_j‖²I − ρ_jρ_jᵀ)^† Σ ρ_j × (v_j − ċ), ρ_j = x_j − c: no rotation about the line
    of two (or collinear) points.
    points, velocities # (M, 3) [m], [m/s] -> (v_vo (6,), ṙ_vo [m/s], virtual object)
    """
    P = np.asarray(points, dtype=float)
    V = np.asarray(velocities, dtype=float)
    if V.shape != P.shape or not np.all(np.isfinite(V)):
        raise ControllerError(f"fingertip velocities have shape {V.shape}; allowed: {P.shape}, "
                              "finite [m/s]")
    vo = min_enclosing_sphere(P) if vo is None else vo
    sup = list(vo.support)
    h = 1e-6
    cp, rp = circumsphere(P[sup] + h * V[sup])
    cm, rm = circumsphere(P[sup] - h * V[sup])
    cdot = (cp - cm) / (2 * h)
    rdot = (rp - rm) / (2 * h)
    if hand_omega is not None:
        w = np.asarray(hand_omega, dtype=float).reshape(3)
    else:
        rho = P - vo.centre
        u = V - cdot
        Ihat = np.sum(rho * rho) * np.eye(3) - rho.T @ rho
        rx, ry, rz = rho.T
        ux, uy, uz = u.T
        moment = np.array([ry @ uz - rz @ uy, rz @ ux - rx @ uz, rx @ uy - ry @ ux])  # Σ ρ × u
        w = np.linalg.pinv(Ihat, rcond=1e-6) @ moment
    return np.concatenate([cdot, w]), float(rdot), vo


def human_relative_velocities(velocities: np.ndarray) -> np.ndarray:
    """(27): ṗ_r,j^h = ṗ_j − ṗ_j+1 for the M − 1 fingertip pairs.   (M, 3) -> (M−1, 3)"""
    V = np.asarray(velocities, dtype=float)
    return V[:-1] - V[1:]


def normals(p: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """n̂_i = (p_i − c_o)/‖p_i − c_o‖, from the object centre to each end effector.  -> (N, 3)"""
    d = np.asarray(p, dtype=float) - np.asarray(centre, dtype=float)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(n < 1e-9):
        raise ControllerError("normals: an end effector is at the object centre; allowed: "
                              "contacts away from the centre")
    return d / n


@dataclass(frozen=True)
class ForwardCommand:
    """The operator's command for the team (forward mapping result)."""

    v_c_d: np.ndarray  # desired cooperative twist (29) [m/s; rad/s]   # (6,)
    v_r_d: np.ndarray  # desired relative twists (30), pair layout       # (N−1, 6)
    v_vo: np.ndarray  # virtual-object twist (26)                       # (6,)
    r_vo: float  # virtual-object radius [m]
    dr_vo: float  # signed radius rate ṙ_vo [m/s]
    s_d: float  # r_o / r_vo
    normals: np.ndarray  # n̂_i # (N, 3)
    virtual_object: VirtualObject


def forward_mapping(fingertips: np.ndarray, velocities: np.ndarray, p_robots: np.ndarray,
                    object_centre: np.ndarray | None = None, r_o: float | None = None,
                    hand_omega: np.ndarray | None = None, scale_c: float = 1.0,
                    min_radius: float = 0.005,
                    vo: VirtualObject | None = None) -> ForwardCommand:
    """(26)–(30): fingertip motion -> v_c^d, v_r^d for N robots.

    fingertips, velocities # (M, 3) [m], [m/s]; p_robots # (N, 3) [m] end-effector positions;
    object_centre [m] defaults to the mean of p_robots; r_o [m] defaults to the mean distance
    of the end effectors from it; scale_c scales v_c^d (1 in the paper); r_vo is floored at
    min_radius [m] in s_d so that touching fingertips cannot blow up the scaling; ``vo``: the
    fingertips' virtual object if already known (:func:`min_enclosing_sphere`).
    """
    v_vo, dr, vo = virtual_object_twist(fingertips, velocities, hand_omega, vo)
    P = np.asarray(p_robots, dtype=float)
    c_o = P.mean(axis=0) if object_centre is None else np.asarray(object_centre, dtype=float)
    nh = normals(P, c_o)
    ro = float(np.mean(np.linalg.norm(P - c_o, axis=1))) if r_o is None else float(r_o)
    s_d = ro / max(vo.radius, min_radius)
    v_r = np.zeros((P.shape[0] - 1, 6))
    v_r[:, :3] = (s_d * dr) * (nh[:-1] - nh[1:])  # s_d ṙ_vo J_r n̂
    return ForwardCommand(v_c_d=scale_c * v_vo, v_r_d=v_r, v_vo=v_vo, r_vo=vo.radius, dr_vo=dr,
                          s_d=s_d, normals=nh, virtual_object=vo)


def fingertip_grasp_matrix(rho: np.ndarray) -> np.ndarray:
    """G_h = [[I … I], [S(ρ_1) … S(ρ_M)]] for point contacts at ρ_j.   (M, 3) -> (6, 3M)"""
    m = rho.shape[0]
    G = np.zeros((6, 3 * m))
    for j in range(m):
        G[:3, 3 * j:3 * j + 3] = np.eye(3)
        G[3:, 3 * j:3 * j + 3] = skew(rho[j])
    return G


def internal_force(h_r_m: np.ndarray, normals_robot: np.ndarray) -> float:
    """σ = (1/N) (J_r n̂)ᵀ h_r^m [N]: the mean internal force along the robots' normals
    (positive = squeezing). h_r_m # (N−1, 6) pair layout, normals_robot # (N, 3)."""
    nh = np.asarray(normals_robot, dtype=float)
    jn = nh[:-1] - nh[1:]
    return float(np.sum(jn * np.asarray(h_r_m, dtype=float)[:, :3]) / nh.shape[0])


def internal_force_load_free(h_m: np.ndarray, p: np.ndarray, normals_out: np.ndarray,
                             centre: np.ndarray | None = None) -> float:
    """σ [N] of the squeeze alone: the mean over the contacts of the internal part of the
    measured contact forces along the outward normals, σ = (1/N) Σ n̂_i · f_int,i.

    f_int = (I − G⁺G) f is the part of the measured forces f_i = h_m,i[:3] (ON the end
    effectors, from the object) that exerts no net wrench on the object: G = [I … I;
    S(ρ_1) … S(ρ_N)] is the grasp matrix of point contacts at ρ_i = p_i − c (c: ``centre``,
    default the mean of p). The minimum-norm share of any net wrench on the object (its
    weight, its inertia, an external load) drops out exactly, and so does the weight however
    unevenly the pads carry it (with horizontal normals, vertical forces have no internal
    part); the inertia-weighted split of :func:`internal_force` leaks part of the load into σ.
    Only a force pushed unevenly ALONG the contact normals is a change of squeeze, and is
    counted as one. Contact torques are not squeeze and are left out.
    h_m # (N, 6), p # (N, 3) [m], normals_out # (N, 3) (from the centre to each contact).
    """
    P = np.asarray(p, dtype=float)
    nh = np.asarray(normals_out, dtype=float)
    F = np.asarray(h_m, dtype=float)[:, :3]
    if centre is None:  # the fast path of the loop (the same projection, see below)
        return float(np.sum(nh * _internal_part_about_centroid(F, P - P.mean(axis=0)))
                     / nh.shape[0])
    f = F.reshape(-1)
    G = fingertip_grasp_matrix(P - np.asarray(centre, dtype=float))
    f_int = f - np.linalg.pinv(G, rcond=1e-9) @ (G @ f)
    return float(np.sum(nh * f_int.reshape(-1, 3)) / nh.shape[0])


def _internal_part_about_centroid(f: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(I − G⁺G) f for contacts ρ_i about their centroid (Σ ρ_i = 0), without forming G.

    G⁺G = Gᵀ(GGᵀ)⁺G, and with Σ ρ_i = 0 the 6×6 GGᵀ is block diagonal: N I for the net
    force and A = Σ (|ρ_i|² I − ρ_i ρ_iᵀ) for the net moment. So f_int,i = f_i − F/N −
    (A⁺ m) × ρ_i with F = Σ f_i, m = Σ ρ_i × f_i; A⁺ drops eigenvalues below 1e-18 of the
    largest singular value squared, the cut of ``pinv(G, rcond=1e-9)`` (contacts on a line,
    N = 2, leave the moment about that line undetermined). f, ρ # (N, 3) -> (N, 3).
    """
    n = f.shape[0]
    net = f.sum(axis=0) / n
    rx, ry, rz = rho.T
    fx, fy, fz = f.T
    m = np.array([ry @ fz - rz @ fy, rz @ fx - rx @ fz, rx @ fy - ry @ fx])  # Σ ρ_i × f_i
    RR = rho.T @ rho
    A = np.trace(RR) * np.eye(3) - RR
    w, V = np.linalg.eigh(A)
    cut = 1e-18 * max(float(n), float(w[-1]))
    inv = np.where(w > cut, 1.0 / np.where(w > cut, w, 1.0), 0.0)
    lx, ly, lz = V @ (inv * (V.T @ m))
    out = f - net
    out[:, 0] -= ly * rz - lz * ry  # − λ × ρ_i
    out[:, 1] -= lz * rx - lx * rz
    out[:, 2] -= lx * ry - ly * rx
    return out


@dataclass(frozen=True)
class BackwardForces:
    """Forces to render on the M fingertips (ON the fingertips, world frame) [N]."""

    forces: np.ndarray  # f^h = f_e + f_i   # (M, 3)
    external: np.ndarray  # s_h G_h^† h_c^m   # (M, 3)
    internal: np.ndarray  # s_h N_Gh ξ        # (M, 3)
    sigma: float  # internal force along the normals [N] (before s_h)


def backward_mapping(h_c_m: np.ndarray, h_r_m: np.ndarray, normals_robot: np.ndarray,
                     fingertips: np.ndarray, s_h: float = 1.0,
                     vo: VirtualObject | None = None,
                     include_external: bool = True,
                     sigma: float | None = None) -> BackwardForces:
    """(31) with the consistent (32): team wrenches -> fingertip forces (see module doc).

    h_c_m # (6,) measured external wrench on the object frame; h_r_m # (N−1, 6) measured
    internal wrenches (pair layout); normals_robot # (N, 3); fingertips # (M, 3) [m];
    sigma [N]: the internal force to render if already known (e.g.
    :func:`internal_force_load_free`), else σ of (32) from h_r_m.
    """
    P = np.asarray(fingertips, dtype=float)
    vo = min_enclosing_sphere(P) if vo is None else vo
    rho = P - vo.centre
    m = P.shape[0]
    nr = np.linalg.norm(rho, axis=1, keepdims=True)
    rho_hat = rho / np.maximum(nr, 1e-9)
    G = fingertip_grasp_matrix(rho)
    Gp = np.linalg.pinv(G, rcond=1e-9)
    if sigma is None:
        sigma = internal_force(h_r_m, normals_robot)
    xi = sigma * rho_hat.reshape(-1)
    f_int = s_h * (xi - Gp @ (G @ xi))
    f_ext = (s_h * (Gp @ np.asarray(h_c_m, dtype=float)) if include_external
             else np.zeros(3 * m))
    return BackwardForces(forces=(f_ext + f_int).reshape(m, 3), external=f_ext.reshape(m, 3),
                          internal=f_int.reshape(m, 3), sigma=sigma)


@dataclass(frozen=True)
class ThimbleLimits:
    """The device's pose limits (pi_thimble.limits.DeviceLimits defaults)."""

    tilt_max: float = math.radians(30.0)  # combined tilt √(α²+β²) [rad]
    d_max: float = 0.005  # platform displacement toward the pad [m]

    def __post_init__(self) -> None:
        if not (0.0 < self.tilt_max <= math.radians(45.0)):
            raise ControllerError(f"ThimbleLimits.tilt_max = {self.tilt_max!r}; allowed: "
                                  "(0, 0.785] rad")
        if not (0.0 < self.d_max <= 0.02):
            raise ControllerError(f"ThimbleLimits.d_max = {self.d_max!r}; allowed: (0, 0.02] m")


@dataclass(frozen=True)
class ThimblePose:
    """A thimble command (α, β, d) within the limits, and whether the limits changed it."""

    alpha: float  # roll [rad]
    beta: float  # pitch [rad]
    d: float  # displacement [m]
    clipped: bool
    reasons: tuple[str, ...]  # "tilt", "d_high", "not_pressing", "not_finite"


def thimble_mapping(f_t: np.ndarray, s_h: float = S_H, k_t: float = K_T,
                    limits: ThimbleLimits | None = None) -> ThimblePose:
    """(α, β, d) = (atan(ᵗf_x/ᵗf_z), atan(ᵗf_y/ᵗf_z), s_h k_t ‖ᵗf‖), within the limits.

    f_t # (3,) force on the finger in the thimble frame [N].
    """
    lim = limits or ThimbleLimits()
    f = np.asarray(f_t, dtype=float).reshape(3)
    if not np.all(np.isfinite(f)):
        return ThimblePose(0.0, 0.0, 0.0, True, ("not_finite",))
    fx, fy, fz = (float(x) for x in f)
    if fz <= 1e-9:
        pressing = bool(np.linalg.norm(f) > 1e-9)
        return ThimblePose(0.0, 0.0, 0.0, pressing, ("not_pressing",) if pressing else ())
    alpha = math.atan(fx / fz)
    beta = math.atan(fy / fz)
    d = s_h * k_t * math.sqrt(fx * fx + fy * fy + fz * fz)
    reasons: list[str] = []
    tilt = math.hypot(alpha, beta)
    if tilt > lim.tilt_max:
        k = lim.tilt_max / tilt
        alpha, beta = alpha * k, beta * k
        reasons.append("tilt")
    if d > lim.d_max:
        d = lim.d_max
        reasons.append("d_high")
    return ThimblePose(alpha, beta, d, bool(reasons), tuple(reasons))


def thimble_commands(forces_world: np.ndarray, R_thimbles: np.ndarray, s_h: float = S_H,
                     k_t: float = K_T, limits: ThimbleLimits | None = None) -> list[ThimblePose]:
    """The thimble mapping for M fingertips: ᵗf_j = R_t,jᵀ f_j.

    forces_world # (M, 3) [N] (from :func:`backward_mapping` with s_h = 1),
    R_thimbles # (M, 3, 3) thimble orientations in {w}.
    """
    F = np.asarray(forces_world, dtype=float)
    R = np.asarray(R_thimbles, dtype=float)
    ft = np.einsum("mji,mj->mi", R, F)
    return [thimble_mapping(ft[j], s_h, k_t, limits) for j in range(F.shape[0])]
