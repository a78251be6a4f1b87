"""The device's force estimate: the FSR's reading, corrected for its creep and hysteresis by the
platform's displacement (docs/device.md, "The force estimate").

Pure (time is passed in), one :meth:`ForceObserver.update` per device period. An FSR 400 is
precise from one moment to the next but its gain drifts (docs/hardware.md): its conductance
creeps up under a held load (under 5 % per decade of time, per the data sheet) and reads up to
10 % high on the unloading branch (hysteresis), while the calibration holds on the loading
branch. The platform's displacement d has neither: with the finger's stiffness k and contact
gap g constant within a press, F = k (d − g) is a second, creep-free measurement of the force.
It is noisy (the finger's own slow motion shifts its gap, the servo counts quantise d) but
unbiased over time. So, for each press:

1. **Loading: the reference line.** From the first contact (FSR ≥ ``contact_n``) the FSR is on
   its loading branch, the one the calibration was fitted on, and has had no time to creep:
   its reading is taken as the truth until the platform comes to rest (it moved less than
   ``rest_m`` in ``rest_s`` and the force rose less than ``settle_frac``), the force falls from
   its peak while the platform no longer presses deeper (the first unloading), or
   ``load_max_s`` passed. A line F_ref(d) = F_a + b (d − d_a) is kept through the mean of the
   last ``anchor_samples`` (d, F) samples (d taken ``delay_s`` earlier: the force answers the
   applied d that late), with b the least-squares slope of the loading samples above 30 % of
   the peak (``k_fallback`` when they do not spread by ``min_spread_m``), within
   [k_min, k_max].
2. **Holding: the gain.** After the loading, r = LP(F_fsr) / LP(F_ref(d)) (first-order low
   passes of ``tau_s``, long enough to average the finger's 0.1–0.5 Hz motion and the servo
   steps) is the FSR's gain against the line, and the estimate is F_fsr / ŝ with ŝ = r · K.
3. **The line's own error, K.** The finger's motion at the instant of the loading shifts the
   line by k · x_f / F: ±10 % for a stiff finger moving 0.1 mm at 2 N, 1 % for a soft one; the
   loading's reading itself is uncertain by ``loading_error``. Over the window ``window_s``
   after the loading, the mean gain r_W is compared with what the data sheet expects there:
   the FSR half-way through its hysteresis band (regulation keeps it cycling through small
   loops) and half its largest creep, (1 + h/2)(1 + c/2 · log10(1+t)), uncertain by the
   uniform spread of both (σ_p). The line's error is taken as the share
   w = σ_e² / (σ_e² + σ_p²) of the difference, with σ_e² = (b · σ_d / F_a)² +
   ``loading_error``², σ_d the platform's own (detrended) motion while regulating: a soft or
   still finger keeps most of its line, a stiff moving one leans on the data sheet. K follows
   1 / (1 + w · (r_W / prior − 1)) with a time constant of ``k_tau_s``, then stays.
4. **Bounds.** ŝ stays within what the data sheet allows after a loading:
   [1 − 2.5 · repeatability, (1 + h)(1 + c · log10(1 + t_press))(1 + 2.5 · repeatability)],
   so no estimate can claim more than the part's documented errors.

Released (the FSR reads nothing: below its break force) the press ends and everything starts
again at the next contact (the emulated FSR, like a real one, recovers when unloaded). A
reading that is not finite passes through (the caller treats it as missing); the observer
holds its state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum


@dataclass(frozen=True)
class ForceObserverParams:
    """Tuning of the force estimate (see the module doc); the FSR figures are the data
    sheet's (docs/hardware.md)."""

    contact_n: float = 0.3  #: a press starts when the FSR reads this [N]
    delay_s: float = 0.01  #: the force answers the applied d this much later [s]
    rest_m: float = 3e-5  #: the loading ends when d moved less than this …
    rest_s: float = 0.04  #: … over this long [s] (two servo frames)
    rest_min_s: float = 0.1  #: but not before this long after the contact [s]
    settle_frac: float = 0.02  #: … and the force rose less than this share …
    settle_n: float = 0.02  #: … (or this much [N]) over the same time
    unload_frac: float = 0.03  #: … or when the force fell this share …
    unload_n: float = 0.05  #: … (at least this much [N]) below its peak
    load_max_s: float = 1.0  #: … or at the latest this long after the contact [s]
    anchor_samples: int = 3  #: loading samples averaged for the line's anchor
    min_spread_m: float = 1e-4  #: loading d spread needed for a fitted slope [m]
    k_min_n_m: float = 100.0  #: slope bounds [N/m]
    k_max_n_m: float = 5000.0
    tau_s: float = 5.0  #: low pass of the gain [s]
    window_s: tuple[float, float] = (3.0, 15.0)  #: K's window after the loading [s]
    window_min_s: float = 0.5  #: K moves once the window holds this much data [s]
    k_tau_s: float = 1.0  #: time constant with which K follows its target [s]
    hysteresis: float = 0.10  #: unloading branch reads up to this much high [-]
    creep_per_decade: float = 0.05  #: largest creep per decade of time [-]
    repeatability: float = 0.02  #: press to press [-]
    #: how far the loading's own reading may be from the calibrated branch (1σ): the press's
    #: repeatability, and the small load reversals of the servo frames against the pad's
    #: damping that move it part-way up the hysteresis band [-]
    loading_error: float = 0.025


class Phase(Enum):
    """Where the observer is in a press."""

    IDLE = "idle"  #: no press (the FSR reads below the contact force)
    LOADING = "loading"  #: first loading: the FSR's reading is the truth
    HOLDING = "holding"  #: the gain is observed against the loading's line


class ForceObserver:
    """One thimble's force estimate (see the module doc)."""

    def __init__(self, params: ForceObserverParams | None = None) -> None:
        self.p = params or ForceObserverParams()
        self._d_hist: list[float] = []
        self.reset()

    def reset(self) -> None:
        """Forget the press (a new contact starts a new loading)."""
        self.phase = Phase.IDLE
        self.gain = 1.0  #: ŝ, the FSR's reading over the estimated true force [-]
        self.k_line = 1.0  #: K, the correction of the loading's line [-]
        self.weight = 0.0  #: w, the share of the data sheet's prior in K [-]
        self.slope_n_m = math.nan  #: b, the line's slope [N/m]
        self.t_press = 0.0  #: time since the contact [s]
        self._t_hold = 0.0
        self._peak = 0.0
        self._load: list[tuple[float, float]] = []
        self._f_a = 0.0
        self._d_a = 0.0
        self._num = 0.0
        self._den = 0.0
        self._w = [0.0] * 10  # window sums: n, ΣF, ΣF_ref, ΣL, Σt, Σt², Σd, Σd², Σtd, spare
        self._d_hist.clear()

    # ------------------------------------------------------------------ the line

    def reference(self, d: float) -> float:
        """The loading's line at displacement d [m]: the force it stands for [N] (NaN before
        a loading)."""
        if self.phase is not Phase.HOLDING:
            return math.nan
        return self._f_a + self.slope_n_m * (d - self._d_a)

    def _fit(self, k_fallback: float) -> None:
        p = self.p
        load = self._load
        tail = load[-p.anchor_samples:]
        self._d_a = sum(s[0] for s in tail) / len(tail)
        self._f_a = sum(s[1] for s in tail) / len(tail)
        pts = [s for s in load if s[1] >= 0.3 * self._peak]
        slope = k_fallback
        if len(pts) >= 3 and max(s[0] for s in pts) - min(s[0] for s in pts) >= p.min_spread_m:
            n = len(pts)
            md = sum(s[0] for s in pts) / n
            mf = sum(s[1] for s in pts) / n
            sdd = sum((s[0] - md) ** 2 for s in pts)
            slope = sum((s[0] - md) * (s[1] - mf) for s in pts) / sdd
        if not math.isfinite(slope):
            slope = p.k_max_n_m
        self.slope_n_m = min(max(slope, p.k_min_n_m), p.k_max_n_m)

    # ------------------------------------------------------------------ bounds

    def bounds(self) -> tuple[float, float]:
        """The gain the data sheet allows now, after a loading [-]."""
        p = self.p
        rep = 1.0 + 2.5 * p.repeatability
        hi = (1.0 + p.hysteresis) * (1.0 + p.creep_per_decade * math.log10(1.0 + self.t_press))
        return 1.0 - 2.5 * p.repeatability, hi * rep

    # ------------------------------------------------------------------ one period

    def update(self, dt: float, force_n: float, d: float, k_fallback: float) -> float:
        """One period of ``dt`` [s]: the FSR's filtered, calibrated force [N] (0 below its break
        force) and the displacement the platform was commanded to [m]; ``k_fallback`` [N/m] is
        the slope to use when the loading does not spread (the force loop's estimate).
        Returns the estimated force [N]."""
        p = self.p
        hist = self._d_hist
        hist.append(d)
        n_keep = max(int(round(p.delay_s / dt)), int(round(p.rest_s / dt))) + 1 if dt > 0 else 1
        if len(hist) > n_keep:
            del hist[: len(hist) - n_keep]
        if not math.isfinite(force_n) or not dt > 0.0:
            return force_n
        if force_n <= 0.0:  # the FSR reads nothing: released
            if self.phase is not Phase.IDLE:
                self.reset()
                hist.append(d)
            return force_n
        if self.phase is Phase.IDLE:
            if force_n < p.contact_n:
                return force_n
            self.phase = Phase.LOADING
            self._peak = force_n
        self.t_press += dt
        if self.phase is Phase.LOADING:
            self._loading(dt, force_n, d, k_fallback)
            return force_n if self.phase is Phase.LOADING else force_n / self.gain
        if force_n >= p.contact_n:
            self._holding(dt, force_n, d)
        return force_n / self.gain

    def _loading(self, dt: float, force_n: float, d: float, k_fallback: float) -> None:
        p = self.p
        hist = self._d_hist
        n_delay = min(len(hist) - 1, int(round(p.delay_s / dt)))
        self._load.append((hist[-1 - n_delay], force_n))
        n_rest = int(round(p.rest_s / dt))
        load = self._load
        moved = hist[-1] - hist[-1 - n_rest] if len(hist) > n_rest else math.inf
        at_rest = (self.t_press >= p.rest_min_s and n_rest < len(load) and abs(moved) < p.rest_m
                   and force_n - load[-1 - n_rest][1] < max(p.settle_n,
                                                            p.settle_frac * force_n))
        # a dip while the platform still presses deeper is the servo frames, not an unloading
        unloading = (moved < p.rest_m
                     and force_n < self._peak - max(p.unload_n, p.unload_frac * self._peak))
        self._peak = max(self._peak, force_n)
        if not (at_rest or unloading or self.t_press >= p.load_max_s):
            return
        self._fit(k_fallback)
        self.phase = Phase.HOLDING
        self._num = force_n
        self._den = self.reference(d)
        self._t_hold = 0.0

    def _holding(self, dt: float, force_n: float, d: float) -> None:
        p = self.p
        self._t_hold += dt
        ref = self.reference(d)
        a = 1.0 - math.exp(-dt / p.tau_s)
        self._num += a * (force_n - self._num)
        self._den += a * (ref - self._den)
        r = self._num / self._den if self._den > 0.0 else 1.0
        w0, w1 = p.window_s
        th = self._t_hold
        if w0 <= th <= w1:
            self._window(dt, force_n, ref, d, th)
        lo, hi = self.bounds()
        self.gain = min(max(r * self.k_line, lo), hi)

    def _window(self, dt: float, force_n: float, ref: float, d: float, th: float) -> None:
        p = self.p
        s = self._w
        s[0] += 1.0
        s[1] += force_n
        s[2] += ref
        s[3] += math.log10(1.0 + self.t_press)
        s[4] += th
        s[5] += th * th
        s[6] += d
        s[7] += d * d
        s[8] += th * d
        n = s[0]
        if n * dt < p.window_min_s or s[2] <= 0.0:
            return
        r_w = s[1] / s[2]
        log_t = s[3] / n
        mt, md = s[4] / n, s[6] / n
        var_t = s[5] / n - mt * mt
        var_d = s[7] / n - md * md
        cov = s[8] / n - mt * md
        if var_t > 0.0:
            var_d -= cov * cov / var_t  # the slow drift of d is the gain's, not the finger's
        sig_e = math.hypot(self.slope_n_m * math.sqrt(max(var_d, 0.0)) / self._f_a,
                           p.loading_error)
        h, c = p.hysteresis, p.creep_per_decade
        prior = (1.0 + 0.5 * h) * (1.0 + 0.5 * c * log_t)
        var_p = h * h / 12.0 + (c * log_t) ** 2 / 12.0  # uniform over the data sheet's range
        w = sig_e * sig_e / (sig_e * sig_e + var_p)
        self.weight = w
        target = 1.0 / (1.0 + w * (r_w / prior - 1.0))
        self.k_line += (1.0 - math.exp(-dt / p.k_tau_s)) * (target - self.k_line)


__all__ = ["ForceObserver", "ForceObserverParams", "Phase"]
