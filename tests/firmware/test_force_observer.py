"""The force estimate (pi_thimble.force_observer), pure: a synthetic linear finger read by a
synthetic FSR whose gain drifts, the platform held as a regulator would hold it."""

from __future__ import annotations

import math

import pytest
from pi_thimble.force_observer import ForceObserver, ForceObserverParams, Phase

DT = 0.01
K = 800.0  # the synthetic finger [N/m]
GAP = 0.0005  # [m]


def fsr_gain(t: float) -> float:
    """The synthetic FSR: on its loading branch at first, then half-way up a 10 % hysteresis
    band within a second, creeping 5 % per decade of time (the data sheet's largest)."""
    hyst = 0.05 * min(1.0, max(0.0, t - 0.5))
    return (1.0 + hyst) * (1.0 + 0.05 * math.log10(1.0 + t))


def press(obs: ForceObserver, seconds: float, asked: float = 2.0, t0: float = 0.0
          ) -> list[tuple[float, float, float]]:
    """A regulator's press: the platform ramps into the finger in 0.3 s, then is moved so that
    the *estimate* holds ``asked`` (an ideal regulator on the observer's output); returns
    (t, true force, estimate) per period."""
    out = []
    d = GAP
    for i in range(int(round(seconds / DT))):
        t = t0 + i * DT
        if t < 0.3:
            d = GAP + (asked / K) * (t / 0.3)
        true = max(0.0, K * (d - GAP))
        est = obs.update(DT, true * fsr_gain(t), d, 2000.0)
        if t >= 0.3 and est > 0:
            d += (asked - est) / K * 0.5  # converge on the estimate
        out.append((t, true, est))
    return out


def test_a_drifting_fsr_is_corrected_by_the_platform_displacement() -> None:
    obs = ForceObserver()
    trace = press(obs, 60.0)
    assert obs.phase is Phase.HOLDING
    assert obs.slope_n_m == pytest.approx(K, rel=0.05)  # the loading's line
    late = [true for t, true, _ in trace if t >= 30.0]
    # the FSR reads 5 % (hysteresis) + 9 % (creep) high by then: uncorrected, the finger would
    # feel 2 / 1.14 = 1.75 N. Corrected within 3 %: the data sheet's prior (half the largest
    # creep) takes part of the line's correction, and this FSR creeps at the largest rate.
    assert sum(late) / len(late) == pytest.approx(2.0, rel=0.03)
    assert obs.gain == pytest.approx(fsr_gain(60.0), rel=0.03)


def test_release_ends_the_press_and_a_new_contact_loads_again() -> None:
    obs = ForceObserver()
    press(obs, 10.0)
    assert obs.phase is Phase.HOLDING and obs.gain > 1.03
    assert obs.update(DT, 0.0, GAP, 2000.0) == 0.0  # below the FSR's break force: released
    assert obs.phase is Phase.IDLE and obs.gain == 1.0
    assert obs.update(DT, 0.2, GAP, 2000.0) == 0.2  # under the contact force: no press yet
    assert obs.phase is Phase.IDLE
    assert obs.update(DT, 0.5, GAP, 2000.0) == 0.5  # contact: loading, the reading is the truth
    assert obs.phase is Phase.LOADING


def test_a_missing_reading_passes_through_and_changes_nothing() -> None:
    obs = ForceObserver()
    press(obs, 5.0)
    gain, phase = obs.gain, obs.phase
    assert math.isnan(obs.update(DT, math.nan, GAP + 0.0025, 2000.0))
    assert (obs.gain, obs.phase) == (gain, phase)


def test_the_gain_never_leaves_the_data_sheet_envelope() -> None:
    # a finger pushed 1 mm deeper into the thimble after the loading looks like a huge drift:
    # the correction stops at what the FSR's documented errors can explain
    obs = ForceObserver()
    press(obs, 2.0)
    d = GAP + 2.0 / K
    for _ in range(int(20.0 / DT)):
        obs.update(DT, K * (d + 0.001 - GAP), d, 2000.0)
    lo, hi = obs.bounds()
    p = ForceObserverParams()
    assert obs.gain == pytest.approx(hi)
    assert hi <= (1 + p.hysteresis) * (1 + p.creep_per_decade * math.log10(1 + obs.t_press)) \
        * (1 + 2.5 * p.repeatability) + 1e-12
    assert lo == pytest.approx(1 - 2.5 * p.repeatability)
