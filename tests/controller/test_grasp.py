"""host.controller.grasp: squeeze sensing under noise and bias, load compensation, preload."""

from __future__ import annotations

import numpy as np
import pytest

from host.controller.errors import ControllerError
from host.controller.grasp import (
    LoadCompensation,
    SqueezeSensing,
    as_pure_squeeze,
    closing_pattern,
    moment_preload,
    squeeze_moments,
    squeeze_pattern,
)


def _tared(rng: np.random.Generator, n: int, std: float, bias: np.ndarray) -> SqueezeSensing:
    s = SqueezeSensing(n, 1e-3, threshold=1.0)
    for _ in range(200):
        s.tare_sample(bias + rng.normal(0.0, std, n))
    s.tare()
    return s


@pytest.mark.parametrize("seed", range(5))
def test_no_false_contact_with_1N_noise_and_2N_bias(seed: int) -> None:
    rng = np.random.default_rng(seed)
    bias = np.array([2.0, -2.0, 2.0, 1.0])
    s = _tared(rng, 4, 1.0, bias)
    np.testing.assert_allclose(s.bias, bias, atol=0.3)  # 1 N / sqrt(200) ≈ 0.07 N
    for _ in range(5000):  # 5 s of free space
        s.update(bias + rng.normal(0.0, 1.0, 4))
        assert not s.contact.any()


def test_contact_detected_within_milliseconds_and_released() -> None:
    rng = np.random.default_rng(1)
    bias = np.full(2, 2.0)
    s = _tared(rng, 2, 1.0, bias)
    k_on = None
    for k in range(100):
        f = np.array([10.0, 0.0]) if k >= 20 else np.zeros(2)
        s.update(bias + f + rng.normal(0.0, 1.0, 2))
        if s.contact[0] and k_on is None:
            k_on = k
        assert not s.contact[1]
    assert k_on is not None and 20 <= k_on <= 30  # ≤ 10 ms after the 10 N step
    for _ in range(100):
        s.update(bias + rng.normal(0.0, 1.0, 2))
    assert not s.contact[0]


def test_tare_needs_samples() -> None:
    with pytest.raises(ControllerError, match="tare"):
        SqueezeSensing(2, 1e-3).tare()


def test_load_compensation_identifies_holds_and_fades() -> None:
    lc = LoadCompensation(cutoff_hz=2.0, ramp_s=0.1)
    load = np.array([0.0, 0.0, -4.9, 0.0, 0.0, 0.0])
    assert lc.step(load, 1e-3) is None  # not armed: nothing applied
    lc.arm()
    for _ in range(3000):
        h = lc.step(load, 1e-3)
    np.testing.assert_allclose(h, -load, atol=1e-3)
    lc.freeze()
    for _ in range(100):
        h = lc.step(np.zeros(6), 1e-3)  # the estimate is held
    np.testing.assert_allclose(h, -load, atol=1e-3)


def test_a_frozen_average_keeps_less_noise_than_the_frozen_low_pass() -> None:
    """The estimate frozen after ``average()`` is the mean of h_c^m since then: with 1 N of
    white noise on a 4.9 N load, its error over 20 seeds is a few times smaller than the
    2 Hz low-pass's last sample (the 0.2 N of y offset that cost (i) N = 6 its mean goal)."""
    load = np.array([0.0, 0.0, -4.9, 0.0, 0.0, 0.0])
    err_lp, err_avg = [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        noise = rng.normal(0.0, 1.0, (6000, 6))
        out = []
        for use_average in (False, True):
            lc = LoadCompensation(cutoff_hz=2.0, ramp_s=0.1)
            lc.arm()
            for k in range(6000):
                if use_average and k == 3000:
                    lc.average()  # the last 3 s
                lc.step(load + noise[k], 1e-3)
            lc.freeze()
            out.append(lc.step(np.zeros(6), 1e-3))
            np.testing.assert_allclose(lc.step(load * 5, 1e-3), out[-1])  # held
        err_lp.append(np.abs(out[0] + load).max())
        err_avg.append(np.abs(out[1] + load).max())
        # the mean itself, computed apart
        np.testing.assert_allclose(out[1], -(load + noise[3000:].mean(axis=0)), atol=1e-12)
    assert np.mean(err_avg) < 0.3 * np.mean(err_lp), (np.mean(err_avg), np.mean(err_lp))


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8])
def test_preload_gives_every_pad_the_squeeze_and_no_moment(n: int) -> None:
    th = np.pi / 2 + 2 * np.pi * np.arange(n) / n
    u = np.stack([np.cos(th), np.sin(th), np.zeros(n)], axis=1)
    n_hat, r = -u, 0.12 * u
    f_pair = squeeze_pattern(n_hat)  # per newton
    m_pair = squeeze_moments(n_hat, r)
    # pad i receives h_r,i − h_r,i−1 (force) and m_i − r_i,i+1 × f_i − m_i−1 (moment)
    z = np.zeros((1, 3))
    fp = np.vstack([f_pair, z]) - np.vstack([z, f_pair])
    lever = np.vstack([np.cross(r[:-1] - r[1:], f_pair), z])
    mp = np.vstack([m_pair, z]) - lever - np.vstack([z, m_pair])
    np.testing.assert_allclose(fp, n_hat, atol=1e-12)
    np.testing.assert_allclose(mp, 0.0, atol=1e-12)
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    assert moment_preload(q, n_hat, r, 15.0, 0.0) is None
    assert moment_preload(q, n_hat, r, 15.0, 15.0).shape == (n - 1, 4)


def _ring(n: int) -> np.ndarray:
    """Inward unit normals of n pads evenly around a vertical cylinder."""
    a = 2 * np.pi * np.arange(n) / n
    return -np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)


def _pad_forces(v_r: np.ndarray) -> np.ndarray:
    """J_rᵀ h_r of a translational pair pattern: pad i gets h_i − h_i−1.   (N−1, 3) -> (N, 3)"""
    z = np.zeros((1, 3))
    return np.vstack([v_r, z]) - np.vstack([z, v_r])


@pytest.mark.parametrize("n", [3, 4, 6, 8])
def test_as_pure_squeeze_presses_every_pad_along_its_normal(n: int) -> None:
    n_in = _ring(n)
    v = np.zeros((n - 1, 6))
    v[:, :3] = -0.01 * closing_pattern(-n_in)  # (30) closing: s ṙ J_r n̂ with ṙ < 0, n̂ out
    v[:, 3:] = 0.123  # rotational rows are kept
    f_closing = _pad_forces(v[:, :3])
    tangential = np.linalg.norm(f_closing - np.sum(f_closing * n_in, 1)[:, None] * n_in, axis=1)
    assert tangential[0] > 0.4 * np.linalg.norm(f_closing[0])  # the end pads: turned ≥ 24°
    out = as_pure_squeeze(v, -n_in, -n_in, 1.0)
    f = _pad_forces(out[:, :3])
    normal = np.sum(f * n_in, axis=1)
    np.testing.assert_allclose(f, normal[:, None] * n_in, atol=1e-12)  # along each normal
    np.testing.assert_allclose(normal, normal[0], rtol=1e-12)  # the same on every pad
    np.testing.assert_allclose(normal.mean(), np.sum(f_closing * n_in, 1).mean(), rtol=1e-12)
    np.testing.assert_array_equal(out[:, 3:], v[:, 3:])
    half = as_pure_squeeze(v, -n_in, -n_in, 0.5)
    np.testing.assert_allclose(half, 0.5 * (v + out), atol=1e-15)
    np.testing.assert_array_equal(as_pure_squeeze(v, -n_in, -n_in, 0.0), v)
    np.testing.assert_array_equal(as_pure_squeeze(v, -n_in, -n_in, -3.0), v)


def test_as_pure_squeeze_leaves_two_pads_alone() -> None:
    n_in = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    v = np.zeros((1, 6))
    v[0, :3] = -0.02 * closing_pattern(-n_in)[0]
    np.testing.assert_allclose(as_pure_squeeze(v, -n_in, -n_in, 1.0), v, atol=1e-15)
