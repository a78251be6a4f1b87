"""Replay of a recording reproduces the recorded operator."""

from __future__ import annotations

import numpy as np
import pytest

from host.operators import OperatorConfigError, OperatorError, is_stale
from host.operators.replay import ReplayOperator, load_operator_samples
from host.operators.scripted import ScriptedOperator, ScriptedParams
from host.recording.recorder import Recorder


class FakeClock:
    def __init__(self, t: float = 50.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def recording(tmp_path):
    """A 3 s scripted run recorded at 100 Hz, plus another channel."""
    path = tmp_path / "op.mcap"
    op = ScriptedOperator(ScriptedParams(seed=5), threaded=False)
    originals = []
    with Recorder(path) as rec:
        for k in range(300):
            t = 10.0 + 0.01 * k
            s = op.step(t)
            originals.append(s)
            rec.write_operator(s)
            rec.write("/robots/state", t, {"k": k})
    return path, originals


def test_as_fast_as_asked_reproduces_every_sample(recording):
    path, originals = recording
    with ReplayOperator(path, speed=None) as rp:
        assert len(rp) == 300 and rp.duration == pytest.approx(2.99)
        got = [rp.next_sample() for _ in range(300)]
        assert rp.next_sample() is None and rp.finished
    for a, b in zip(got, originals, strict=True):
        np.testing.assert_array_equal(a.fingertips, b.fingertips)
        assert a.phase == b.phase and a.fingertip_names == b.fingertip_names
        np.testing.assert_array_equal(a.hand_pose.position, b.hand_pose.position)
    assert [s.seq for s in got] == list(range(300))
    assert rp.stats.samples == 300 and rp.stats.gaps == 0


def test_timed_playback_follows_recorded_timing(recording):
    path, originals = recording
    clock = FakeClock()
    rp = ReplayOperator(path, speed=2.0, clock=clock)
    with rp:
        s0 = rp.latest()  # playback starts at the first query
        np.testing.assert_array_equal(s0.fingertips, originals[0].fingertips)
        assert s0.t == 50.0 and not is_stale(s0, clock.t, 0.05)
        clock.t += 0.5  # 1.0 s into the recording at speed 2
        s = rp.latest()
        np.testing.assert_array_equal(s.fingertips, originals[100].fingertips)
        assert s.t == pytest.approx(50.5)
        clock.t += 10.0  # past the end: the last sample stays, and goes stale
        s = rp.latest()
        np.testing.assert_array_equal(s.fingertips, originals[-1].fingertips)
        assert rp.finished and is_stale(s, clock.t, 0.1)
        assert rp.stats.gaps == 99 + 198  # 0 -> 100 -> 299: the samples in between skipped


def test_looping_step_on_simulated_time(recording):
    path, originals = recording
    rp = ReplayOperator(path, speed=1.0, loop=True)
    span = 3.0  # 2.99 s plus one period
    s = rp.step(0.0)
    s = rp.step(span + 0.5)
    np.testing.assert_array_equal(s.fingertips, originals[50].fingertips)
    assert s.seq == 300 + 50 and not rp.finished
    rp.close()
    rp.close()


def test_bad_arguments(recording, tmp_path):
    path, _ = recording
    with pytest.raises(OperatorConfigError):
        ReplayOperator(path, speed=0.0)
    with pytest.raises(OperatorError):
        ReplayOperator(path, channel="/nothing")
    with pytest.raises(OperatorError):
        ReplayOperator(path, speed=None).step(1.0)
    assert len(load_operator_samples(path)) == 300
