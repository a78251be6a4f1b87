"""The operator interface: samples validate themselves, staleness, dict form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.operators import (
    OperatorConfigError,
    OperatorPayloadError,
    OperatorSample,
    default_finger_names,
    is_stale,
    sample_from_dict,
    sample_to_dict,
    should_freeze,
)


def _sample(t: float = 1.0, tips=None, valid=(True, True), **kw) -> OperatorSample:
    tips = np.array([[0.0, -0.04, 0.1], [0.0, 0.04, 0.1]]) if tips is None else tips
    return OperatorSample(t=t, fingertips=tips, fingertip_names=("thumb", "index"),
                          valid_mask=np.array(valid), **kw)


def test_nan_rows_are_invalid_and_arrays_are_frozen():
    s = _sample(tips=np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    assert s.valid_mask.tolist() == [True, False] and not s.valid and s.m == 2
    with pytest.raises(ValueError):
        s.fingertips[0, 0] = 1.0


@pytest.mark.parametrize("kw", [
    {"tips": np.zeros((2, 2))},
    {"valid": (True,)},
])
def test_shapes_are_checked(kw):
    with pytest.raises(OperatorConfigError):
        _sample(**kw)


def test_is_stale_and_freeze():
    s = _sample(t=10.0)
    assert is_stale(None, 0.0, 0.1)
    assert not is_stale(s, 10.05, 0.1)
    assert is_stale(s, 10.2, 0.1)
    assert not is_stale(s, 9.0, 0.1)  # clock skew: from the future is not stale
    # receipt time wins over the source's clock
    remote = _sample(t=-5000.0, t_rx=10.0)
    assert not is_stale(remote, 10.05, 0.1)
    untracked = _sample(t=10.0, valid=(True, False))
    assert not is_stale(untracked, 10.0, 0.1) and should_freeze(untracked, 10.0, 0.1)
    assert should_freeze(s, 11.0, 0.1) and not should_freeze(s, 10.0, 0.1)
    with pytest.raises(OperatorConfigError):
        is_stale(s, 10.0, 0.0)


def test_dict_round_trip_with_nan_and_hand():
    s = _sample(tips=np.array([[0.1, 0.2, 0.3], [np.nan, np.nan, np.nan]]), seq=7,
                hand_pose=(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0, 0.0])),
                phase="carry")
    d = sample_to_dict(s)
    assert d["fingertips"][1] == [None, None, None]
    back = sample_from_dict(d)
    assert back.seq == 7 and back.phase == "carry" and back.valid_mask.tolist() == [True, False]
    np.testing.assert_array_equal(back.fingertips[0], [0.1, 0.2, 0.3])
    assert math.isnan(back.fingertips[1, 0])
    np.testing.assert_array_equal(back.hand_pose.position, [1.0, 2.0, 3.0])


@pytest.mark.parametrize("bad", [
    [], {}, {"fingertips": []}, {"fingertips": [[1, 2]]}, {"fingertips": [[1, 2, 3]], "names": []},
    {"fingertips": [[1, 2, 3]], "valid": [True, False]}, {"fingertips": [["a", 2, 3]]},
    {"fingertips": [[1, 2, 3]], "t": "x"}, {"fingertips": [[1, 2, 3]], "hand": {"position": [1]}},
])
def test_bad_dicts_raise_payload_error_only(bad):
    with pytest.raises(OperatorPayloadError):
        sample_from_dict(bad)


def test_default_names():
    assert default_finger_names(2) == ("thumb", "index")
    assert default_finger_names(6)[-1] == "finger5"
