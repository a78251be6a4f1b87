"""The haptic channel end to end, in real processes: two emulated thimble services (their
fingers set through the emulator, unknown to the host), Zenoh on 127.0.0.1, the MuJoCo team
and the session. Every process is stopped by ThimbleServices, even on failure."""

from __future__ import annotations

import numpy as np
import pytest

from host.experiments.iv import PickPlaceConfig, run_pick_and_place
from host.operators.scripted import PhaseDurations
from host.recording.recorder import read_recording

SHORT = PhaseDurations(approach=0.3, close=3.0, lift=1.5, carry=1.5, place=1.0, open=1.0)
S_H = 4.7 / 30.0


@pytest.mark.timeout(180)
def test_an_operator_asking_more_than_can_be_rendered_is_saturated_not_run_away(tmp_path):
    # 30 N of squeeze would need 4.7 N at the fingertips: the thimbles render at most
    # 0.85 × 4 N = 3.4 N (σ_max ≈ 21.7 N); the squeeze must stay within σ_max + 10 %
    res = run_pick_and_place(PickPlaceConfig(
        2, tmp_path, seed=3, stem="sat", finger_stiffness=1000.0, figures=False,
        operator_params={"durations": SHORT, "target_force_n": 30.0},
        session_overrides={"duration_s": 6.5}, services_dir=tmp_path / "devices"))
    m, summary = res.metrics, res.summary
    rec = read_recording(res.recording)
    fmax = [msg["force_max"] for name in ("thumb", "index")
            for _, msg in rec[f"/thimble/{name}/state"] if msg["mode"] in ("ACTIVE", 1)]
    # σ_max as the governor sees it through the run: the thimbles' reported force_max. Its
    # upper end (the 90th percentile: a transient low report while a platform settles is not
    # the renderable maximum, and within a press force_max falls by the FSR's gain over the
    # force estimate, up to ~8 % here, since the device keeps the FSR's own reading under
    # 0.85 × cap: the squeeze met the first, higher one)
    sigma_max = float(np.percentile([f for f in fmax if f > 0], 90)) / S_H
    sq = np.array([msg["squeeze_mean"] for _, msg in rec["/subtask/state"]])
    assert 15.0 < sigma_max < 25.0
    assert np.nanmax(sq) <= 1.1 * sigma_max, (np.nanmax(sq), sigma_max)
    assert summary["rendering_saturated_s"] > 0.5 and m["rendering_saturated_s"] > 0.5
    assert any(e["kind"] == "rendering_saturated" for e in summary["events"])
    assert m["felt_and_real_part"] and "saturated" in m["haptic"]
    # saturated, never over the cap (a watchdog SAFE of a stalled host is not the subject)
    reasons = {msg["reason"] for name in ("thumb", "index")
               for _, msg in rec[f"/thimble/{name}/state"]}
    assert not reasons & {"FORCE_CAP", 3}, reasons  # ModeReason.FORCE_CAP (recorded by name)
    assert m["object_dropped"] is False  # judged, and not dropped (None: not judged)


@pytest.mark.timeout(180)
def test_open_loop_pose_rendering_on_a_stiff_finger_is_seen_and_said(tmp_path):
    # POSE rendering assumes 500 N/m; on a 2000 N/m finger the felt force is ~3× the asked
    # one: the metrics must see it and the summary say so
    res = run_pick_and_place(PickPlaceConfig(
        2, tmp_path, seed=4, stem="pose", finger_stiffness=2000.0, rendering="pose",
        figures=False,
        # (the squeeze felt through open-loop rendering never settles near its target: the
        # lift waits 0.5 s for it, not the default 4 s, so the 6.5 s run still manipulates)
        operator_params={"durations": SHORT, "settle_max_s": 0.5},
        session_overrides={"duration_s": 6.5},
        services_dir=tmp_path / "devices"))
    m = res.metrics
    assert m["felt_force_error_rms_pct"] > 10.0
    assert m["felt_and_real_part"] and m["haptic"].startswith("FELT AND REAL FORCE PART")
    assert not m["goals"]["felt_force_error_rms_le_10pct"]
