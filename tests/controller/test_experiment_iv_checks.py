"""(iv)'s loud failures: uneven pads, lost real time, missed goals; pad_share from a series."""

from __future__ import annotations

import numpy as np

from host.experiments import iv as iv


def _series(pf: np.ndarray) -> dict:
    t = np.arange(pf.shape[0]) * 1e-3
    phase = np.array(["close"] * 10 + ["lift"] * (len(t) - 10))
    return {"t": t, "phase": phase, "engaged": np.ones(len(t), bool),
            "on_support": np.zeros(len(t), bool), "pad_forces": pf}


def test_pad_share_is_the_smallest_pads_mean_over_the_mean() -> None:
    pf = np.tile([12.0, 12.0, 3.0], (100, 1))
    pf[:10] = 0.0  # the close phase is not judged
    m = iv.pad_share(_series(pf))
    np.testing.assert_allclose(m["pad_force_mean_per_pad"], [12, 12, 3])
    assert m["pad_force_min"] == 3.0
    assert abs(m["pad_force_min_share"] - 3.0 / 9.0) < 1e-12


def test_failures_are_listed() -> None:
    good = {"object_dropped": False, "pad_force_min_share": 0.8,
            "pad_force_mean_per_pad": [10, 8], "realtime_kept": True,
            "session": {"realtime_factor": 1.0}, "goals": {"no_drop": True}}
    assert iv.failures(good) == []
    bad = dict(good, object_dropped=True, pad_force_min_share=0.2, realtime_kept=False,
               session={"realtime_factor": 0.76}, goals={"no_drop": False})
    text = " | ".join(iv.failures(bad))
    for word in ("dropped", "uneven grasp", "real time lost", "goal no_drop missed"):
        assert word in text
