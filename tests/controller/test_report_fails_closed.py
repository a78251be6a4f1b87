"""The session report's drop verdict fails closed: a recording without the object's pose, or
one whose object samples do not line up with the held control ticks, is never judged "not
dropped"."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from host.experiments import session_report
from host.experiments.session_report import MetricsError, dropped, goal_check, metrics, series


def recording(n: int = 400, *, obj: bool = True, skip: range = range(0),
              fall_at: int | None = None) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """A synthetic 200 Hz recording: approach, then lift and carry (held, engaged), the box
    at 0.3 m riding with the grasp; ``skip``: object samples left out; ``fall_at``: the box
    falls to the floor from that tick on."""
    st, ob = [], []
    for k in range(n):
        t = k / 200.0
        phase = "approach" if k < n // 4 else "carry"
        p_c = [0.5 + 1e-4 * k, 0.0, 0.3]
        st.append((t, {"t": t, "v_c": [0.0] * 6, "v_c_d": [0.0] * 6, "phase": phase,
                       "engaged": phase == "carry", "squeeze_mean": 12.0, "sigma": 12.0,
                       "p_c": p_c, "frozen": False}))
        if obj and k not in skip:
            z = 0.05 if fall_at is not None and k >= fall_at else 0.3
            ob.append((t, {"t": t, "position": [p_c[0], 0.0, z], "pad_forces": [12.0, 12.0],
                           "on_support": False}))
    rec = {"/subtask/state": st, "/session/info": [(0.0, {"planned_displacement": [0.0] * 3})]}
    if obj:
        rec["/sim/object"] = ob
    return rec


def test_a_held_box_is_judged_not_dropped_and_a_fall_is_a_drop() -> None:
    assert dropped(series(recording())) is False
    assert dropped(series(recording(fall_at=300))) is True


def test_no_object_pose_is_not_judged_and_never_a_pass() -> None:
    s = series(recording(obj=False))
    with pytest.raises(MetricsError, match="no /sim/object"):
        dropped(s)
    m = metrics(s)
    assert m["object_dropped"] is None
    assert goal_check(m)["no_drop"] is False
    assert math.isnan(m["place_error"])


def test_object_samples_missing_in_the_held_window_raise() -> None:
    s = series(recording(skip=range(250, 260)))  # ten held ticks without their box
    with pytest.raises(MetricsError, match="no sample at 10 of the 300 held control ticks"):
        dropped(s)
    with pytest.raises(MetricsError):
        session_report.metrics(s)


def test_object_samples_missing_outside_the_held_window_are_ignored() -> None:
    s = series(recording(skip=range(10, 20)))  # during the approach (not held)
    assert s["obj_p"].shape[0] == s["t"].shape[0] - 10
    assert dropped(s) is False
    s = series(recording(skip=range(10, 20), fall_at=350))  # and a real fall still counts
    assert dropped(s) is True
    assert np.isfinite(s["obj_p"]).all()
