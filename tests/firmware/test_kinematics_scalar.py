"""kinematics.pulses_for_pose (the device's plain-float IK) agrees with inverse_kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pi_thimble import kinematics as k

GEOMETRIES = [
    k.PlatformGeometry(),
    k.PlatformGeometry(direction=(1, -1, 1), rest_height_m=0.001,
                       zero_angle_rad=(-0.2, -0.1, 0.0), center_us=(1490.0, 1500.0, 1510.0),
                       vertex_angles_rad=(1.5, 3.7, 5.8)),
]


@pytest.mark.parametrize("g", GEOMETRIES)
def test_same_pulses_and_range_flag(g: k.PlatformGeometry) -> None:
    rng = np.random.default_rng(3)
    for _ in range(3000):
        a, b = rng.uniform(-2.0, 2.0, 2)
        d = rng.uniform(-0.01, 0.02)
        ik = k.inverse_kinematics(g, a, b, d)
        p, ok = k.pulses_for_pose(g, a, b, d)
        assert np.max(np.abs(ik.pulses_us - np.asarray(p))) < 1e-9
        assert ok == ik.in_range


def test_rest_pose_and_not_finite() -> None:
    g = k.PlatformGeometry()
    p, ok = k.pulses_for_pose(g, 0.0, 0.0, 0.0)
    assert ok and np.allclose(p, k.rest_pulses(g), atol=1e-9)
    p, ok = k.pulses_for_pose(g, math.nan, 0.0, 0.0)
    assert not ok and all(math.isnan(x) for x in p)  # limits.limit_pulses handles NaN
