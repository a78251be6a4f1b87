"""The FORCE-mode regulator: the platform displacement d that makes the force estimate (the FSR
corrected for its creep and hysteresis, :mod:`pi_thimble.force_observer`) read the set point.

Pure (time is passed in), one :meth:`ForceLoop.step` per device period. The plant is the
finger pad, F ≈ k (d − g) beyond a contact gap g, with k and g unknown to the device (they
differ per finger and change as the finger moves); between the command and the force lie the
servos (50 Hz frames, speed limit), the platform and the FSR's low-pass. The loop:

- **Integral law, gain scheduled on the measured finger:** ḋ = (2π·bandwidth_hz / k̂)·(F* − F).
  With k̂ = k the open loop is ω_c/s (crossover ω_c = 2π·2.5 Hz ≈ 16 rad/s) behind a delay
  of about 30–40 ms (servo frame, FSR filter, loop period): phase margin ≈ 55°, a nearly
  first-order step response (time constant 1/ω_c ≈ 65 ms). Measured over the emulator
  (tests/firmware/test_force_loop.py), a 0 → 2 N step settles to ±5 % in 0.17–0.41 s for
  250–2000 N/m with at most 2 % overshoot (4 % of the pad's true force). k̂ starts at the
  stiff end of the range, so a finger not yet measured lowers the loop gain, never raises it.
- **Stiffness and gap estimate:** an exponentially weighted least-squares line F = k (d − g)
  through the (d, F) samples in contact (memory ``estimate_tau_s``; d taken
  ``estimate_delay_s`` earlier: servo frame, servo travel and FSR filter delay the force behind
  the command), updated only while d varies by more than ``estimate_min_spread_m`` (a held
  platform says nothing about k); k̂
  is kept in [k_min, k_max] and starts at ``k_init_n_m``, the stiff end of the range, so that a
  finger not yet measured makes the loop slower, never unstable.
- **Contact** begins when the force reaches ``contact_n`` and ends when it falls below
  ``release_n`` (the FSR near its break force): a first touch that dips just under
  ``contact_n`` is still the finger, not a reason to back off to a shallow approach limit.
- **Approach:** without contact while a force is asked, the platform moves
  toward the finger at ``approach_speed_m_s``, no farther than the estimated gap +
  max(``touch_margin_m``, 2 ``contact_n`` / k̂) (or ``search_d_m`` before any contact);
  asked for nothing, it waits at the estimated gap − ``touch_margin_m`` (0 before any contact).
- **Finger lifted off the platform:** no contact at the approach limit for ``lift_s`` means no
  finger: ``force_max`` reads 0 until contact returns and the platform stays at the approach
  limit, so a finger put back where it was meets at most ``touch_margin_m`` of indentation
  (≤ 1 N for the stiffest finger of the range). A finger put back less deep is not searched
  for while a force is asked (that search could press a finger put back deeper); once the
  host asks for nothing for ``lift_s``, the gap estimate is forgotten and the next request
  searches up to ``search_d_m`` at the approach speed, as at the first contact. Contact lost
  while pressing deep: d falls back to the approach limit at once (bounded only by the device's
  rate limit).
- **SAFE in between:** after a watchdog SAFE (a host that paused) the device resumes the last
  regulated d once commands are fresh again (the platform returns at ``d_rate_max_m_s``,
  ≈ 0.15 s for 4.5 mm, then regulates); after a force-cap SAFE or a fault it starts again from the
  platform's pose (:meth:`ForceLoop.reset`).
- **Limits and anti-windup:** the set point is clipped to ``cap_ratio`` × the force cap it is
  given (the safety machine's retract threshold is never the regulation target; the device
  gives the cap over the FSR's gain, so the FSR's own reading stays under it too); d is
  clipped to [0, d_limit]; at a clip, or when the device reports the pose unreachable (servo pulses
  saturated, :meth:`ForceLoop.hold`), the integrator keeps the last reachable d instead of
  winding up; |ḋ| ≤ ``d_rate_max_m_s``.
- **What it can render:** :meth:`ForceLoop.force_max`, the State's ``force_max``: in contact
  min(cap_ratio × cap, F + k̂ · (d_limit − d) · travel_margin) (the force now plus what the
  travel left adds; ĝ does not enter), else min(cap_ratio × cap, k̂ · (d_limit − ĝ) ·
  travel_margin); the lower end of the renderable range is the FSR's break force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ForceLoopParams:
    """Tuning of the FORCE-mode regulator (see the module doc)."""

    bandwidth_hz: float = 2.5  #: crossover of the loop with k̂ = k [Hz]
    k_init_n_m: float = 2000.0  #: stiffness assumed before the finger is measured [N/m]
    k_min_n_m: float = 100.0  #: estimate bounds [N/m]
    k_max_n_m: float = 5000.0
    contact_n: float = 0.3  #: measured force that counts as contact [N] (> FSR break force)
    release_n: float = 0.25  #: … and below which it ends [N] (the FSR near its break force)
    approach_speed_m_s: float = 0.02  #: platform speed toward a finger not touched [m/s]
    search_d_m: float = 0.0025  #: farthest travel without contact before any contact [m]
    touch_margin_m: float = 0.0005  #: approach limit beyond the estimated gap [m] (at least
    #: what gives 2 × contact_n on the measured finger, so a soft finger is still felt)
    lift_s: float = 0.3  #: no contact this long at the approach limit → no finger [s]
    cap_ratio: float = 0.85  #: set point ≤ this × force cap [-]
    travel_margin: float = 0.95  #: force_max uses this share of the remaining travel [-]
    d_rate_max_m_s: float = 0.03  #: |ḋ| of the regulator [m/s]
    estimate_tau_s: float = 1.0  #: memory of the stiffness estimate [s]
    estimate_min_spread_m: float = 0.0001  #: d spread needed to update k̂ [m]
    estimate_delay_s: float = 0.02  #: the force answers the commanded d this much later [s]
    resume_s: float = 0.15  #: after a pause, the resumed d is held this long before "no contact"


class ForceLoop:
    """One thimble's force regulator (see the module doc). ``d`` is the displacement it asks."""

    def __init__(self, params: ForceLoopParams | None = None) -> None:
        self.p = params or ForceLoopParams()
        self.d = 0.0
        self.k_hat = self.p.k_init_n_m
        self.gap_hat: float | None = None
        self.contact = False
        self.finger_present = True
        self.set_point = 0.0  #: the set point regulated now (after the cap clip) [N]
        self._no_contact_s = 0.0
        # exponentially weighted sums of (d, F) in contact: w, Σd, ΣF, Σd², ΣdF
        self._s = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._d_hist: list[float] = []
        self._grace_s = 0.0
        self._resume_d: float | None = None
        self._force = 0.0

    def reset(self, d: float) -> None:
        """Start again from the applied displacement d [m] (entering FORCE, back to ACTIVE);
        what was learnt about the finger is kept."""
        self.d = max(0.0, float(d))
        self._no_contact_s = 0.0

    def resume(self, d_applied: float) -> None:
        """Commands are fresh again after a watchdog pause: from the applied d [m] the platform
        returns to the last regulated d at ``d_rate_max_m_s`` (fast, but slow enough that the
        finger's damping adds little), while "no contact" is not "finger lost"; the (d, F)
        samples of the way back are not the finger's line: the estimate restarts."""
        self._grace_s = self.p.resume_s
        self._resume_d = self.d
        self.d = max(0.0, float(d_applied))
        self._s = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._d_hist.clear()

    def hold(self, d: float) -> None:
        """The device could not reach the last d (pulses saturated): keep d [m] (anti-windup)."""
        self.d = max(0.0, float(d))

    def force_max(self, d_limit: float, force_cap: float) -> float:
        """The largest force this thimble can render now [N] (0: no finger sensed).

        In contact: the force measured now plus k̂ times the travel left (only the slope is
        estimated, so an error in ĝ does not matter); otherwise from ĝ (0 before contact)."""
        if not self.finger_present:
            return 0.0
        cap = self.p.cap_ratio * force_cap
        if self.contact:
            more = self.k_hat * max(0.0, d_limit - self.d) * self.p.travel_margin
            return max(0.0, min(cap, self._force + more))
        gap = self.gap_hat if self.gap_hat is not None else 0.0
        travel = max(0.0, d_limit - gap) * self.p.travel_margin
        return max(0.0, min(cap, self.k_hat * travel))

    def _approach_limit(self, d_limit: float) -> float:
        p = self.p
        if self.gap_hat is None:
            lim = p.search_d_m
        else:
            lim = self.gap_hat + max(p.touch_margin_m, 2.0 * p.contact_n / self.k_hat)
        return min(d_limit, max(0.0, lim))

    def _estimate(self, dt: float, d: float, f: float) -> None:
        p = self.p
        a = math.exp(-dt / p.estimate_tau_s)
        s = self._s
        s[0] = a * s[0] + 1.0
        s[1] = a * s[1] + d
        s[2] = a * s[2] + f
        s[3] = a * s[3] + d * d
        s[4] = a * s[4] + d * f
        w = s[0]
        md, mf = s[1] / w, s[2] / w
        var = s[3] / w - md * md
        if var > p.estimate_min_spread_m**2:
            k = (s[4] / w - md * mf) / var
            self.k_hat = min(max(k, p.k_min_n_m), p.k_max_n_m)
        self.gap_hat = max(0.0, md - mf / self.k_hat)

    def step(self, dt: float, force_n: float, set_point_n: float, d_limit: float,
             force_cap: float) -> float:
        """One period of ``dt`` [s] with the measured force [N] and the asked one [N]: returns
        the displacement to command [m], within [0, d_limit]."""
        p = self.p
        if not (math.isfinite(force_n) and math.isfinite(set_point_n) and dt > 0.0):
            return self.d  # nothing sensible to do with this sample: hold
        f_set = min(max(set_point_n, 0.0), p.cap_ratio * force_cap)
        self.set_point = f_set
        contact = force_n >= (p.release_n if self.contact else p.contact_n)
        d0 = self.d
        step_max = p.d_rate_max_m_s * dt
        hist = self._d_hist
        hist.append(d0)
        n_delay = max(0, int(round(p.estimate_delay_s / dt)))
        if len(hist) > n_delay + 1:
            del hist[: len(hist) - n_delay - 1]
        self._force = max(0.0, force_n)
        rd = self._resume_d
        if rd is not None and self._grace_s > 0.0 and d0 < rd and force_n < f_set:
            # on the way back after a pause: up to the last regulated d, then regulate
            self._grace_s -= dt
            self.d = min(rd, d0 + step_max, d_limit)
            return self.d
        self._resume_d = None
        if contact:
            resuming = self._grace_s > 0.0
            self._grace_s = 0.0
            self.contact = True
            self.finger_present = True
            self._no_contact_s = 0.0
            if not resuming:
                self._estimate(dt, hist[0], force_n)
            gain = 2.0 * math.pi * p.bandwidth_hz / self.k_hat
            dd = min(max(gain * (f_set - force_n) * dt, -step_max), step_max)
            d = d0 + dd
        elif self._grace_s > 0.0:  # resuming after a pause: the platform is on its way
            self._grace_s -= dt
            d = d0
        else:
            if self.contact:  # contact lost: no memory of d across the gap
                self._s = [0.0, 0.0, 0.0, 0.0, 0.0]
            self.contact = False
            lim = self._approach_limit(d_limit)
            if f_set >= p.contact_n:
                ap = p.approach_speed_m_s * dt
                d = min(d0 + ap, lim) if d0 < lim else lim
                if d >= lim - 1e-9:
                    self._no_contact_s += dt
                    if self._no_contact_s >= p.lift_s:
                        self.finger_present = False
                else:
                    self._no_contact_s = 0.0
            else:
                wait = 0.0 if self.gap_hat is None else max(0.0, self.gap_hat - p.touch_margin_m)
                ap = p.approach_speed_m_s * dt
                d = min(d0, wait) if d0 > wait else min(d0 + ap, wait)
                if self.finger_present:
                    self._no_contact_s = 0.0
                else:  # no finger and nothing asked: forget where it was after lift_s
                    self._no_contact_s += dt
                    if self._no_contact_s >= p.lift_s:
                        self.gap_hat = None
                        self.finger_present = True
                        self._no_contact_s = 0.0
        self.d = min(max(d, 0.0), d_limit)
        return self.d


__all__ = ["ForceLoop", "ForceLoopParams"]
