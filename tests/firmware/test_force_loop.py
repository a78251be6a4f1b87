"""The device's FORCE-mode regulator (pi_thimble.force_loop) in the device service over the
emulated thimble (chips, servos, platform, finger, FSR), on a simulated clock.

The fingers here are set explicitly (the emulator's fields), never the regulator's
assumption: it starts from k_init = 2000 N/m and learns the finger from its FSR."""

from __future__ import annotations

import importlib.util
import math
import statistics
import sys
from pathlib import Path

import pytest
from pi_thimble.force_loop import ForceLoop, ForceLoopParams
from pi_thimble.protocol import Mode

_spec = importlib.util.spec_from_file_location("_force_rig",
                                               Path(__file__).with_name("_force_rig.py"))
_rig = importlib.util.module_from_spec(_spec)
sys.modules["_force_rig"] = _rig
_spec.loader.exec_module(_rig)
rig_config, run_force, settling_time, smoothed = (_rig.rig_config, _rig.run_force,
                                                  _rig.settling_time, _rig.smoothed)

#: documented in docs/device.md: a 0 → 2 N step settles (±5 %, 0.1 s mean) within this [s];
#: the clock is simulated (the run is deterministic), so no margin for a busy machine
SETTLE_S = 0.6
#: "without overshoot": the 0.1 s mean never leaves the ±5 % band above the set point
#: (measured ≤ 2.04 N), and no single reading or true pad force exceeds it by 10 % (the FSR's
#: read noise and the servos' steps; measured ≤ 2.04 / 2.08 N at 2000 N/m)
OVERSHOOT_MEAN, OVERSHOOT_PEAK = 0.05, 0.10
#: the finger's stiffness as the regulator learns it: within 20 % (measured −16 % at worst,
#: 836 for 1000 N/m: the channels rounded jointly leave the fit a smaller spread of d; k̂ sets
#: only the loop's gain and force_max, the force itself is judged above)
K_HAT_REL = 0.20


def _step(t: float) -> float:
    return 2.0 if t >= 0.5 else 0.0


@pytest.mark.parametrize("stiffness", [250.0, 500.0, 1000.0, 2000.0])
@pytest.mark.parametrize("gap", [0.0002, 0.001])
def test_step_0_to_2n_settles_without_overshoot_or_oscillation(stiffness, gap) -> None:
    cfg = rig_config(finger_stiffness_n_m=stiffness, contact_gap_m=gap, finger_motion_m=0.0)
    tr, dev = run_force(cfg, _step, 3.0)
    assert set(tr.mode) == {Mode.ACTIVE}  # never SAFE, never FAULT
    settle = settling_time(smoothed(tr), 2.0, 0.5, 0.1)
    assert settle <= SETTLE_S, f"settled after {settle:.3f} s (documented {SETTLE_S} s)"
    peaks = (max(smoothed(tr).force), max(tr.force), max(tr.true_force))
    assert peaks[0] <= 2.0 * (1 + OVERSHOOT_MEAN), f"overshoot: 0.1 s mean up to {peaks[0]:.3f} N"
    assert max(peaks[1:]) <= 2.0 * (1 + OVERSHOOT_PEAK), f"peaks (measured, true) {peaks[1:]} N"
    tail = [f for t, f in zip(tr.t, tr.force, strict=True) if t >= 2.0]
    assert statistics.mean(tail) == pytest.approx(2.0, abs=0.03)
    # no oscillation: one-third-count servo steps only (documented ≤ 0.009 N)
    assert statistics.pstdev(tail) <= 0.03
    assert tr.force_target[-1] == pytest.approx(2.0)
    # the finger is learnt, not assumed
    assert dev.force_loop.k_hat == pytest.approx(stiffness, rel=K_HAT_REL), dev.force_loop.k_hat
    assert tr.force_max[-1] >= 2.0


def test_set_point_above_the_cap_is_regulated_at_the_cap_ratio_never_safe() -> None:
    cfg = rig_config(finger_stiffness_n_m=1000.0, contact_gap_m=0.0005, finger_motion_m=0.0)
    fsr: list[float] = []
    tr, dev = run_force(cfg, lambda t: 10.0, 3.0,
                        during=lambda t, d, e: fsr.append(d._fsr_force))
    cap = cfg.limits.force_cap_n * ForceLoopParams().cap_ratio
    assert set(tr.mode) == {Mode.ACTIVE}
    # the set point is clipped so that neither the estimate nor the FSR's own reading (the
    # estimate times the observer's gain) passes cap_ratio × cap
    gain = dev.observer.gain
    assert tr.force_target[-1] == pytest.approx(cap / max(1.0, gain))
    assert max(tr.force) < cfg.limits.force_cap_n and max(fsr) < cfg.limits.force_cap_n
    assert statistics.mean(tr.force[-50:]) == pytest.approx(tr.force_target[-1], abs=0.05)
    assert statistics.mean(fsr[-50:]) == pytest.approx(cap, abs=0.06)


def test_travel_limit_saturates_without_windup() -> None:
    # a soft finger and 5 mm of travel cannot give 2 N: d stops at d_max, force_max says so
    cfg = rig_config(d_max_m=0.005, finger_stiffness_n_m=250.0, contact_gap_m=0.0005,
                     finger_motion_m=0.0)
    tr, dev = run_force(cfg, lambda t: 2.0 if t < 3.0 else 0.6, 5.0)
    at3 = tr.t.index(min(tr.t, key=lambda t: abs(t - 2.99)))
    assert tr.d[at3] == pytest.approx(0.005, abs=1e-6)
    assert tr.force_max[at3] < 2.0 and tr.force_max[at3] == pytest.approx(
        250.0 * 0.0045 * 0.95, rel=0.25)
    # no wind-up: the lower set point is reached as fast as a fresh step would be
    settle = settling_time(smoothed(tr), 0.6, 3.0, 0.06)
    assert settle <= SETTLE_S, f"settled after {settle:.3f} s (documented {SETTLE_S} s)"
    assert set(tr.mode) == {Mode.ACTIVE}


def test_finger_lifted_is_safe_and_found_again() -> None:
    cfg = rig_config(finger_stiffness_n_m=2000.0, contact_gap_m=0.0005, finger_motion_m=0.0)

    def during(t, dev, emu):
        emu.set_fault("finger_removed", 2.0 <= t < 4.0)

    tr, dev = run_force(cfg, lambda t: 2.0, 6.0, during=during)
    lifted = [i for i, t in enumerate(tr.t) if 2.5 <= t < 4.0]
    # the platform does not run to its travel limit: it waits near where the finger was
    assert max(tr.d[i] for i in lifted) <= ForceLoopParams().search_d_m + 1e-9
    assert max(tr.d[i] for i in lifted) <= 0.0005 + 4 * ForceLoopParams().touch_margin_m
    assert all(tr.force_max[i] == 0.0 for i in lifted if tr.t[i] >= 2.6)  # "no finger"
    assert set(tr.mode) == {Mode.ACTIVE}  # no fault (open-divider check), no cap
    # back on the platform: at most touch_margin of indentation, then regulated again
    back = [tr.true_force[i] for i, t in enumerate(tr.t) if t >= 4.0]
    assert max(back) < 3.0  # below the 4 N cap: no SAFE
    assert statistics.mean(tr.force[-50:]) == pytest.approx(2.0, abs=0.05)


def test_a_host_pause_resumes_the_regulated_force_quickly() -> None:
    # commands stop for 0.15 s (watchdog SAFE, the platform retracts), then come back
    cfg = rig_config(finger_stiffness_n_m=500.0, contact_gap_m=0.0005, finger_motion_m=0.0)
    tr, _ = run_force(cfg, lambda t: 2.0, 4.0, send=lambda t: not 2.0 <= t < 2.15)
    assert Mode.SAFE in tr.mode
    back = next(t for t, m in zip(tr.t, tr.mode, strict=True) if t > 2.15 and m == Mode.ACTIVE)
    # the last regulated d is resumed: 2 N again (±10 %) within 0.2 s, not a new search
    assert settling_time(smoothed(tr, 0.03), 2.0, back, 0.2) <= 0.2
    assert max(tr.true_force) < 2.4


def test_moving_finger_is_regulated() -> None:
    cfg = rig_config(finger_stiffness_n_m=2000.0, contact_gap_m=0.0005, finger_motion_m=0.0001,
                     finger_motion_hz=0.5)
    tr, _ = run_force(cfg, lambda t: 2.0, 8.0)
    tail = [f - 2.0 for t, f in zip(tr.t, tr.force, strict=True) if t >= 2.0]
    # open loop the finger's ±0.1 mm would be ±0.2 N (0.14 N rms) at 2000 N/m; documented
    # 0.027 N rms
    rms = math.sqrt(sum(e * e for e in tail) / len(tail))
    assert rms <= 0.05
    true_tail = [f for t, f in zip(tr.t, tr.true_force, strict=True) if t >= 2.0]
    assert statistics.mean(true_tail) == pytest.approx(2.0, rel=0.1)  # FSR spread: ±6 %


def test_pure_loop_holds_on_bad_samples_and_reports_no_finger() -> None:
    loop = ForceLoop()
    loop.reset(0.001)
    assert loop.step(0.01, math.nan, 2.0, 0.005, 4.0) == 0.001
    for _ in range(100):  # asked 2 N, never touched: searches to search_d, then "no finger"
        loop.step(0.01, 0.0, 2.0, 0.005, 4.0)
    assert loop.d == pytest.approx(ForceLoopParams().search_d_m)
    assert loop.force_max(0.005, 4.0) == 0.0
