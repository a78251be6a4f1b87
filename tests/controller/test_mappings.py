"""Forward (26)–(30), backward (31)–(32) and thimble mappings."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from host.controller import mappings as mp
from host.controller import quaternion as quat
from host.controller.errors import ControllerError

ROBOTS2 = np.array([[0.0, 0.15, 0.6], [0.0, -0.15, 0.6]])  # two pads facing along y


def robots(n, radius=0.15):
    ang = 2 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, 0.6)], axis=1)


def test_minimum_sphere_two_points_is_the_midpoint():
    P = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    vo = mp.min_enclosing_sphere(P)
    assert np.allclose(vo.centre, [0.05, 0, 0]) and math.isclose(vo.radius, 0.05)


@pytest.mark.parametrize("m", [3, 4, 5])
def test_minimum_sphere_encloses_and_is_minimal(m):
    rng = np.random.default_rng(m)
    for _ in range(10):
        P = rng.normal(scale=0.05, size=(m, 3))
        vo = mp.min_enclosing_sphere(P)
        d = np.linalg.norm(P - vo.centre, axis=1)
        assert np.all(d <= vo.radius + 1e-9)
        # no sampled centre does better (the optimum is unique)
        for _ in range(200):
            c = vo.centre + rng.normal(scale=0.01, size=3)
            assert np.max(np.linalg.norm(P - c, axis=1)) >= vo.radius - 1e-12


def test_bad_fingertips_are_refused():
    with pytest.raises(ControllerError, match="M >= 2"):
        mp.min_enclosing_sphere(np.zeros((1, 3)))
    with pytest.raises(ControllerError, match="NaN"):
        mp.min_enclosing_sphere(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))


@pytest.mark.parametrize("m", [2, 3, 5])
@pytest.mark.parametrize("n", [2, 3, 4])
def test_opening_and_closing_command_opposite_relative_motions(m, n):
    rng = np.random.default_rng(10 * m + n)
    P = rng.normal(scale=0.04, size=(m, 3))
    vo = mp.min_enclosing_sphere(P)
    out_dir = (P - vo.centre) / np.linalg.norm(P - vo.centre, axis=1, keepdims=True)
    pr = robots(n)
    opening = mp.forward_mapping(P, 0.02 * out_dir, pr)
    closing = mp.forward_mapping(P, -0.02 * out_dir, pr)
    assert opening.dr_vo > 0 > closing.dr_vo  # the SIGNED rate of the radius
    assert np.allclose(opening.v_r_d, -closing.v_r_d)
    assert np.linalg.norm(opening.v_r_d) > 0
    # opening moves every end effector outward along its normal: each pair separates
    d = pr[:-1] - pr[1:]
    assert np.all(np.sum(opening.v_r_d[:, :3] * d, axis=1) > 0)
    assert np.allclose(opening.v_c_d[:3], 0.0, atol=1e-9)


@pytest.mark.parametrize("m", [2, 3, 4])
def test_pure_translation_gives_fingertip_velocity_and_no_relative_motion(m):
    rng = np.random.default_rng(m)
    P = rng.normal(scale=0.04, size=(m, 3))
    v = np.array([0.03, -0.05, 0.02])
    cmd = mp.forward_mapping(P, np.tile(v, (m, 1)), robots(3))
    assert np.allclose(cmd.v_c_d[:3], v, atol=1e-9)
    assert np.allclose(cmd.v_c_d[3:], 0.0, atol=1e-9)
    assert np.allclose(cmd.v_r_d, 0.0, atol=1e-9)
    assert abs(cmd.dr_vo) < 1e-9


def test_rotation_from_three_points_and_from_the_hand_frame():
    P = np.array([[0.05, 0.0, 0.0], [-0.025, 0.04, 0.0], [-0.025, -0.04, 0.0]])
    w = np.array([0.1, -0.2, 0.3])
    vo = mp.min_enclosing_sphere(P)
    V = np.cross(w, P - vo.centre)
    cmd = mp.forward_mapping(P, V, ROBOTS2)
    assert np.allclose(cmd.v_c_d[3:], w, atol=1e-9)
    assert np.allclose(cmd.v_r_d, 0.0, atol=1e-9)
    hand = mp.forward_mapping(P, V, ROBOTS2, hand_omega=np.array([0.0, 0.0, 1.0]))
    assert np.allclose(hand.v_c_d[3:], [0.0, 0.0, 1.0])


def test_two_points_carry_no_rotation_about_their_line():
    P = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    w = np.array([0.7, 0.0, 0.4])  # 0.7 rad/s about the line cannot be seen
    cmd = mp.forward_mapping(P, np.cross(w, P), ROBOTS2)
    assert np.allclose(cmd.v_c_d[3:], [0.0, 0.0, 0.4], atol=1e-9)


def test_scaling_s_d():
    P = np.array([[0.04, 0.0, 0.0], [-0.04, 0.0, 0.0]])
    V = np.array([[0.01, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    cmd = mp.forward_mapping(P, V, ROBOTS2)
    assert math.isclose(cmd.s_d, 0.15 / 0.04)
    # each end effector moves along its normal at s_d ṙ_vo: the pair at 2 s_d ṙ_vo
    assert np.isclose(np.linalg.norm(cmd.v_r_d[0, :3]), 2 * cmd.s_d * 0.01)
    assert cmd.v_r_d[0, 1] > 0  # robot 0 (at +y) moves to +y, robot 1 to −y


@pytest.mark.parametrize("m", [2, 3, 4])
@pytest.mark.parametrize("n", [2, 3, 5])
def test_backward_mapping_of_a_pure_internal_squeeze(m, n):
    pr = robots(n)
    nh = mp.normals(pr, pr.mean(axis=0))
    # the object pushes every end effector outward with 12 N: a self-equilibrated set
    F = 12.0
    h_r_m = np.zeros((n - 1, 6))
    # J_rᵀ h_r = h^m: f_k = Σ_{j≤k} h^m_j (pair layout)
    h_r_m[:, :3] = np.cumsum(F * nh, axis=0)[:-1]
    rng = np.random.default_rng(m + n)
    P = rng.normal(scale=0.04, size=(m, 3)) if m > 2 else np.array([[0.04, 0, 0], [-0.04, 0, 0]])
    res = mp.backward_mapping(np.zeros(6), h_r_m, nh, P, s_h=0.5)
    assert math.isclose(res.sigma, F, rel_tol=1e-12)
    f = res.forces
    # internal: no resultant force or moment on the virtual object
    G = mp.fingertip_grasp_matrix(P - mp.min_enclosing_sphere(P).centre)
    assert np.allclose(G @ f.reshape(-1), 0.0, atol=1e-9)
    if m == 2:
        assert np.allclose(f[0], -f[1])  # equal and opposite
        d = P[0] - P[1]
        assert f[0] @ d > 0 and math.isclose(np.linalg.norm(f[0]), 0.5 * F)  # outward, s_h


def test_backward_mapping_of_an_external_load():
    P = np.array([[0.04, 0, 0], [-0.04, 0, 0]])
    nh = mp.normals(ROBOTS2, ROBOTS2.mean(axis=0))
    h_c_m = np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0])  # the team holds a 1 kg object
    res = mp.backward_mapping(h_c_m, np.zeros((1, 6)), nh, P)
    assert np.allclose(res.forces.sum(axis=0), [0, 0, -9.81])
    assert np.allclose(res.forces[0], res.forces[1])
    assert res.sigma == 0.0


def test_thimble_mapping_formula():
    f = np.array([1.0, -0.5, 4.0])
    t = mp.thimble_mapping(f)
    assert math.isclose(t.alpha, math.atan(0.25)) and math.isclose(t.beta, math.atan(-0.125))
    assert math.isclose(t.d, (4.7 / 30) * 0.002 * np.linalg.norm(f))
    assert not t.clipped
    # in each thimble's own frame
    R = quat.to_matrix(quat.from_rotvec(np.array([0.0, np.pi / 2, 0.0])))  # thimble z = world x
    cmds = mp.thimble_commands(np.array([[5.0, 0.0, 0.0]]), R[None])
    assert abs(cmds[0].alpha) < 1e-12 and math.isclose(cmds[0].d, (4.7 / 30) * 0.002 * 5.0)


def test_thimble_mapping_reports_clipping():
    lim = mp.ThimbleLimits()
    t = mp.thimble_mapping(np.array([10.0, 0.0, 1.0]))
    assert t.clipped and "tilt" in t.reasons and math.isclose(t.alpha, lim.tilt_max)
    t = mp.thimble_mapping(np.array([0.0, 0.0, 100.0]))
    assert t.clipped and "d_high" in t.reasons and t.d == lim.d_max
    t = mp.thimble_mapping(np.array([0.0, 1.0, -3.0]))
    assert t.clipped and t.reasons == ("not_pressing",) and (t.alpha, t.beta, t.d) == (0, 0, 0)
    t = mp.thimble_mapping(np.array([np.nan, 0.0, 1.0]))
    assert t.reasons == ("not_finite",) and t.d == 0.0


@settings(max_examples=300, deadline=None)
@given(hs.lists(hs.floats(-1e4, 1e4, allow_nan=False), min_size=3, max_size=3),
       hs.floats(0.05, 0.7), hs.floats(0.001, 0.02))
def test_thimble_commands_never_exceed_limits(f, tilt_max, d_max):
    lim = mp.ThimbleLimits(tilt_max=tilt_max, d_max=d_max)
    t = mp.thimble_mapping(np.array(f), limits=lim)
    assert math.hypot(t.alpha, t.beta) <= tilt_max * (1 + 1e-12)
    assert 0.0 <= t.d <= d_max
    assert all(math.isfinite(x) for x in (t.alpha, t.beta, t.d))


def test_duality_of_30_and_32():
    """The command direction J_r n̂ of (30) is the measuring direction of σ in (32)."""
    n = 3
    pr = robots(n)
    nh = mp.normals(pr, pr.mean(axis=0))
    h_r = np.random.default_rng(0).normal(size=(n - 1, 6))
    P = np.array([[0.04, 0, 0], [-0.04, 0, 0]])
    cmd = mp.forward_mapping(P, np.array([[0.01, 0, 0], [-0.01, 0, 0]]), pr)
    power = np.sum(cmd.v_r_d * h_r)
    assert math.isclose(power, cmd.s_d * cmd.dr_vo * n * mp.internal_force(h_r, nh))


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8])
def test_load_free_sigma_fast_path_equals_the_grasp_matrix_projection(n):
    """The loop's σ (about the centroid, without forming G) is (I − G⁺G) f along the normals,
    for contacts in general position and on a line (N = 2 always is)."""
    rng = np.random.default_rng(n)
    for k in range(100):
        p = rng.normal(scale=0.1, size=(n, 3))
        if n == 2 or k % 3 == 0:
            p = np.outer(rng.normal(size=n), rng.normal(size=3)) * 0.1
        h = rng.normal(scale=5.0, size=(n, 6))
        nh = rng.normal(size=(n, 3))
        centre = p.mean(axis=0)
        general = mp.internal_force_load_free(h, p, nh, centre=centre)  # the pinv(G) path
        assert mp.internal_force_load_free(h, p, nh) == pytest.approx(general, abs=1e-9)
