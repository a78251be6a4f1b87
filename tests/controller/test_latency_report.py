"""Per-stage latency of the haptic path from recorded messages (host.experiments.latency_report)."""

from __future__ import annotations

import pytest

from host.experiments.latency_report import format_stages, latency_stages


def _rec(offset: float = 0.0) -> dict:
    """A thimble at 100 Hz: the state used at tick t was sampled at t - 3 ms and reached the
    host at once (age 3 ms at the tick); the pose commanded at t shows in the state sampled
    at t + 7 ms. ``offset``: the device clock minus the host's."""
    states, cmds = [], []
    for k in range(100):
        t = 0.01 * k
        pose = (0.001 * k, 0.0, 0.0)
        t_dev = t - 0.003 + offset
        # the state used at tick t shows the pose commanded at t - 0.01
        prev = (0.001 * (k - 1), 0.0, 0.0) if k else (0.0, 0.0, 0.0)
        states.append((t, {"t_device": t_dev, "age": 0.003, "alpha": prev[0], "beta": 0.0,
                           "d": 0.0, "feedback_lost": False}))
        cmds.append((t, {"t_host": t, "alpha": pose[0], "beta": 0.0, "d": 0.0}))
    return {"/thimble/thumb/state": states, "/thimble/thumb/command": cmds}


def test_stages_on_a_shared_clock() -> None:
    lat = latency_stages(_rec())["thumb"]
    assert lat["clock"] == "shared"
    assert lat["sample_to_receive"]["median_ms"] == pytest.approx(0.0, abs=1e-6)
    assert lat["receive_to_use"]["median_ms"] == pytest.approx(3.0)
    assert lat["command_to_apply"]["median_ms"] == pytest.approx(7.0)
    assert lat["sample_to_apply"]["median_ms"] == pytest.approx(10.0)
    assert "thumb: sample to receive" in format_stages({"thumb": lat})[0]


def test_separate_clocks_keep_the_total() -> None:
    a = latency_stages(_rec())["thumb"]
    b = latency_stages(_rec(offset=123.4))["thumb"]
    assert b["clock"] == "separate"
    assert b["sample_to_apply"]["median_ms"] == pytest.approx(
        a["sample_to_apply"]["median_ms"], abs=1e-3)
    assert b["receive_to_use"] == a["receive_to_use"]
    assert "separate clocks" in format_stages({"thumb": b})[0]
