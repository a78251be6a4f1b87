"""Limit functions between a command and the servos (docs/device.md, safety rules). Pure, and never
silent.

Every function reports whether it changed its input (`saturated` / `limited` plus reasons).
Non-finite inputs to `limit_pose` are rejected (no value is returned); `limit_pulses` never
returns a value outside its bounds, whatever it is given.

Tilt limit (chosen here): the combined tilt  sqrt(α² + β²) ≤ tilt_max, enforced by scaling
(α, β) radially so the tilt's direction is kept. For R = R_x(α) R_y(β) the true angle between the
platform normal and z is acos(cos α cos β) ≤ sqrt(α² + β²), so this bound also bounds the true
tilt of the platform by tilt_max.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

from pi_thimble.errors import ConfigError
from pi_thimble.kinematics import Pose

PULSE_HARD_MIN_US = 500.0  # widest pulse band any configuration may ask for [µs]
PULSE_HARD_MAX_US = 2500.0


class LimitReason(StrEnum):
    """Why a limit function changed or refused its input."""

    NOT_FINITE = "not_finite"  # NaN or ±inf in the input → rejected
    TILT = "tilt"  # sqrt(α²+β²) > tilt_max → scaled down
    D_LOW = "d_low"  # d < 0 → 0
    D_HIGH = "d_high"  # d > d_max → d_max
    RATE_TILT = "rate_tilt"  # α or β changed faster than max_tilt_rate
    RATE_D = "rate_d"  # d changed faster than max_d_rate
    PULSE_LOW = "pulse_low"
    PULSE_HIGH = "pulse_high"
    PULSE_NOT_FINITE = "pulse_not_finite"  # NaN pulse → fallback (inside the bounds)


def _finite_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class DeviceLimits:
    """The device's workspace, rate and safety limits (validated on construction)."""

    tilt_max_rad: float = math.radians(30.0)  # max combined tilt sqrt(α²+β²) [rad], ≤ 45°
    d_max_m: float = 0.005  # max displacement toward the pad [m]; s_h k_t ‖f‖ ≈ 3.8 mm at 12 N
    force_cap_n: float = 4.0  # measured finger force that forces a retract [N]
    pulse_min_us: float = 1000.0  # servo pulse bounds [µs], within 500–2500
    pulse_max_us: float = 2000.0
    max_tilt_rate_rad_s: float = 8.0  # per-axis α, β rate limit [rad/s]
    max_d_rate_m_s: float = 0.1  # d rate limit [m/s]

    def __post_init__(self) -> None:
        checks: list[tuple[str, float, float, str]] = [
            ("tilt_max_rad", 0.0, math.radians(45.0), "in (0, 0.785] rad (45°)"),
            ("d_max_m", 0.0, 0.02, "in (0, 0.02] m"),
            ("force_cap_n", 0.0, 50.0, "in (0, 50] N"),
            ("max_tilt_rate_rad_s", 0.0, 1e3, "in (0, 1000] rad/s"),
            ("max_d_rate_m_s", 0.0, 10.0, "in (0, 10] m/s"),
        ]
        for name, lo, hi, allowed in checks:
            v = getattr(self, name)
            if not (_finite_number(v) and lo < v <= hi):
                raise ConfigError(f"limits.{name}", v, allowed)
        for name in ("pulse_min_us", "pulse_max_us"):
            v = getattr(self, name)
            if not (_finite_number(v) and PULSE_HARD_MIN_US <= v <= PULSE_HARD_MAX_US):
                raise ConfigError(f"limits.{name}", v,
                                  f"in [{PULSE_HARD_MIN_US}, {PULSE_HARD_MAX_US}] µs")
        if not self.pulse_min_us < self.pulse_max_us:
            raise ConfigError("limits.pulse_max_us", self.pulse_max_us,
                              f"> pulse_min_us = {self.pulse_min_us}")


@dataclass(frozen=True)
class LimitResult:
    """Outcome of `limit_pose`. A rejection carries no pose (alpha, beta, d are None)."""

    alpha: float | None  # [rad]
    beta: float | None  # [rad]
    d: float | None  # [m]
    saturated: bool  # True when any value was changed
    reasons: tuple[LimitReason, ...]
    rejected: bool = False

    @property
    def pose(self) -> Pose:
        """The limited pose; raises ValueError on a rejection (there is no pose to apply)."""
        if self.rejected or self.alpha is None or self.beta is None or self.d is None:
            raise ValueError(f"pose rejected: {[r.value for r in self.reasons]}")
        return Pose(self.alpha, self.beta, self.d)


class RateResult(NamedTuple):
    """Outcome of `rate_limit`."""

    value: float
    limited: bool


class PulseResult(NamedTuple):
    """Outcome of `limit_pulses`: each pulse within [pulse_min, pulse_max]."""

    pulses_us: tuple[float, ...]
    saturated: bool
    reasons: tuple[LimitReason, ...]


class RampResult(NamedTuple):
    """One step of `ramp_to_safe`."""

    pose: Pose
    done: bool  # the safe pose has been reached


def safe_pose() -> Pose:
    """Level platform, no displacement: no pressure on the finger (docs/device.md, safety rules)."""
    return Pose(0.0, 0.0, 0.0)


_NO_REASONS: tuple[LimitReason, ...] = ()
_isfinite = math.isfinite
_hypot = math.hypot


def clip_pose(alpha: float, beta: float, d: float,
              limits: DeviceLimits) -> tuple[float, float, float, tuple[LimitReason, ...]] | None:
    """:func:`limit_pose`'s rules as a plain tuple ``(α, β, d, reasons)``; None when the input
    is rejected (not finite). The device's command path uses this one (no result object per
    command); ``reasons`` is empty when nothing was changed."""
    try:
        a, b, dd = float(alpha), float(beta), float(d)
    except (TypeError, ValueError):
        return None
    if not (_isfinite(a) and _isfinite(b) and _isfinite(dd)):
        return None
    tilt_max = limits.tilt_max_rad
    if _hypot(a, b) <= tilt_max and 0.0 <= dd <= limits.d_max_m:
        return a, b, dd, _NO_REASONS  # inside the workspace: unchanged
    reasons: list[LimitReason] = []
    tilt = _hypot(a, b)
    if tilt > tilt_max:
        s = tilt_max / tilt
        a, b = a * s, b * s
        # Rounding can leave hypot a hair above the bound; shrink until it is not.
        while _hypot(a, b) > tilt_max:
            a, b = math.nextafter(a, 0.0), math.nextafter(b, 0.0)
        reasons.append(LimitReason.TILT)
    if dd < 0.0:
        dd = 0.0
        reasons.append(LimitReason.D_LOW)
    elif dd > limits.d_max_m:
        dd = limits.d_max_m
        reasons.append(LimitReason.D_HIGH)
    return a, b, dd, tuple(reasons)


def limit_pose(alpha: float, beta: float, d: float, limits: DeviceLimits) -> LimitResult:
    """Clip a pose to the workspace; non-finite input is rejected, never clipped.

    alpha, beta [rad], d [m]. Tilt: radial scaling to sqrt(α²+β²) ≤ tilt_max; d to [0, d_max].
    """
    r = clip_pose(alpha, beta, d, limits)
    if r is None:
        return LimitResult(None, None, None, True, (LimitReason.NOT_FINITE,), rejected=True)
    a, b, dd, reasons = r
    return LimitResult(a, b, dd, bool(reasons), reasons)


def _rate(prev: float, target: float, step: float) -> tuple[float, bool]:
    """:func:`rate_limit` with the step [units] given: (value, limited)."""
    if not _isfinite(target):
        return (prev if _isfinite(prev) else 0.0), True
    if not _isfinite(prev):
        return target, False
    delta = target - prev
    if delta > step:
        return prev + step, True
    if delta < -step:
        return prev - step, True
    return target, False


def rate_limit(prev: float, target: float, max_rate: float, dt: float) -> RateResult:
    """Move from prev toward target by at most max_rate·dt. Units: any, per second.

    A non-finite prev jumps to target (no history); a non-finite target holds prev (limited).
    """
    value, limited = _rate(prev, target, max(0.0, max_rate) * max(0.0, dt))
    return RateResult(value, limited)


def rate_limit_values(prev: Sequence[float], target: Sequence[float], limits: DeviceLimits,
                      dt: float) -> tuple[float, float, float, bool]:
    """:func:`rate_limit_pose` as a plain tuple ``(α, β, d, limited)`` (the device's command
    path: no result objects); prev, target: (α [rad], β [rad], d [m]), dt [s] since prev."""
    dt = max(0.0, dt)
    step_tilt = max(0.0, limits.max_tilt_rate_rad_s) * dt
    a, la = _rate(prev[0], target[0], step_tilt)
    b, lb = _rate(prev[1], target[1], step_tilt)
    d, ld = _rate(prev[2], target[2], max(0.0, limits.max_d_rate_m_s) * dt)
    return a, b, d, la or lb or ld


def rate_limit_pose(prev: Pose, target: Pose, limits: DeviceLimits, dt: float) -> LimitResult:
    """Per-axis rate limits on (α, β) and d; report which applied. dt [s] since prev."""
    ra = rate_limit(prev.alpha, target.alpha, limits.max_tilt_rate_rad_s, dt)
    rb = rate_limit(prev.beta, target.beta, limits.max_tilt_rate_rad_s, dt)
    rd = rate_limit(prev.d, target.d, limits.max_d_rate_m_s, dt)
    reasons: list[LimitReason] = []
    if ra.limited or rb.limited:
        reasons.append(LimitReason.RATE_TILT)
    if rd.limited:
        reasons.append(LimitReason.RATE_D)
    return LimitResult(ra.value, rb.value, rd.value, bool(reasons), tuple(reasons))


def limit_pulses(
    pulses: Sequence[float],
    pulse_min: float,
    pulse_max: float,
    fallback: Sequence[float] | None = None,
) -> PulseResult:
    """Clamp each pulse [µs] into [pulse_min, pulse_max], for any input at all.

    NaN (or anything that is not a number) becomes fallback[i] (default: the band's middle),
    itself clamped; ±inf and huge values clamp to the nearer bound. Raises ConfigError only if
    the bounds themselves are not finite with pulse_min < pulse_max.
    """
    if type(pulse_min) is float and type(pulse_max) is float and (
            -math.inf < pulse_min < pulse_max < math.inf):
        # the common case, every pulse a float inside the band: nothing to change
        ps = tuple(pulses)
        for p in ps:
            if not (type(p) is float and pulse_min <= p <= pulse_max):
                break
        else:
            return PulseResult(ps, False, _NO_REASONS)
    if not (_finite_number(pulse_min) and _finite_number(pulse_max) and pulse_min < pulse_max):
        raise ConfigError("pulse bounds", (pulse_min, pulse_max),
                          "finite numbers with pulse_min < pulse_max")
    lo, hi = float(pulse_min), float(pulse_max)
    mid = 0.5 * (lo + hi)
    out: list[float] = []
    reasons: list[LimitReason] = []
    for i, p in enumerate(pulses):
        try:
            v = float(p)
        except (TypeError, ValueError):
            v = math.nan
        if math.isnan(v):
            fb = mid
            if fallback is not None and i < len(fallback):
                try:
                    fb = float(fallback[i])
                except (TypeError, ValueError):
                    fb = mid
                if math.isnan(fb):
                    fb = mid
            v = fb
            if LimitReason.PULSE_NOT_FINITE not in reasons:
                reasons.append(LimitReason.PULSE_NOT_FINITE)
        if v < lo:
            v = lo
            if LimitReason.PULSE_LOW not in reasons:
                reasons.append(LimitReason.PULSE_LOW)
        elif v > hi:
            v = hi
            if LimitReason.PULSE_HIGH not in reasons:
                reasons.append(LimitReason.PULSE_HIGH)
        out.append(v)
    return PulseResult(tuple(out), bool(reasons), tuple(reasons))


def round_pulses_jointly(pulses: tuple[float, float, float], step_us: float, pulse_min: float,
                         pulse_max: float) -> tuple[float, float, float]:
    """Round three pulses [µs] (already within [pulse_min, pulse_max]) to the output's step, all
    together: each to a neighbouring multiple of ``step_us``, the sum to the nearest one.

    A servo chip sends the nearest multiple of its step (a PCA9685 count is 4.88 µs at 50 Hz,
    about 0.085 mm of platform travel). Rounded one by one, the three channels of a level
    platform step together; rounded jointly, the channels with the largest remainders go up
    first, so the platform's height moves in a third of a step and each channel stays within
    one step of its width. Every change is a whole step, larger than a hobby servo's deadband
    (about 3 µs), so the servos take it. A step ≤ 0 (any width) returns the pulses unchanged;
    no result leaves [pulse_min, pulse_max].
    """
    if not step_us > 0.0:
        return pulses
    xs = (pulses[0] / step_us, pulses[1] / step_us, pulses[2] / step_us)
    counts = [math.floor(x) for x in xs]
    up = int(math.floor(xs[0] + xs[1] + xs[2] + 0.5)) - sum(counts)
    if up > 0:
        for i in sorted(range(3), key=lambda j: counts[j] - xs[j])[:up]:
            counts[i] += 1
    lo, hi = math.ceil(pulse_min / step_us - 1e-9), math.floor(pulse_max / step_us + 1e-9)
    c0, c1, c2 = (min(max(c, lo), hi) for c in counts)
    return c0 * step_us, c1 * step_us, c2 * step_us


def force_cap_exceeded(force: float, cap: float) -> bool:
    """True when the measured force [N] is above cap [N]; a non-finite force counts as exceeded
    (an unreadable force must not keep the platform pressing)."""
    if not math.isfinite(force):
        return True
    return force > cap


def ramp_to_safe(
    current: Pose,
    dt: float,
    ramp_time: float = 0.08,
    limits: DeviceLimits | None = None,
) -> RampResult:
    """One step [dt s] of a straight-line ramp to `safe_pose()`.

    Each axis moves toward zero by at most (its workspace extent / ramp_time)·dt (tilt_max for
    α and β, d_max for d), so any pose in the workspace reaches the safe pose within ramp_time
    (80 ms default, inside the 100 ms of docs/device.md's safety rules). A pose outside the
    workspace is first brought into it; a non-finite one goes to the safe pose at once.
    """
    lim = limits if limits is not None else DeviceLimits()
    if not all(math.isfinite(v) for v in current):
        return RampResult(safe_pose(), True)
    lr = limit_pose(current.alpha, current.beta, current.d, lim)
    pose = lr.pose
    if ramp_time <= 0.0 or not math.isfinite(dt):
        return RampResult(safe_pose(), True)
    # The 1e-9 margin absorbs rounding so that n·dt = ramp_time really lands on zero.
    frac = max(0.0, dt) / ramp_time * (1.0 + 1e-9)
    a = rate_limit(pose.alpha, 0.0, lim.tilt_max_rad * frac, 1.0).value
    b = rate_limit(pose.beta, 0.0, lim.tilt_max_rad * frac, 1.0).value
    d = rate_limit(pose.d, 0.0, lim.d_max_m * frac, 1.0).value
    out = Pose(a, b, d)
    return RampResult(out, out == safe_pose())
