"""Physics of one thimble, standing in for the hardware behind the emulated chips.

Chain (one `step(dt, pulses)`):
  pulses [µs] ─► 3 × ServoModel (50 Hz frames, deadband, 60°/0.1 s speed limit, stuck fault)
  ─► horn angles ─► pi_thimble.kinematics forward kinematics ─► platform pose (α, β, d)
  ─► finger pad: δ = d + x_f(t) − gap (x_f: the finger's own motion into the platform,
     A·sin(2π f t + φ)), F = max(0, k_pad·δ + c_pad·δ̇) while δ > 0, else 0
     (0 with finger_removed)
  ─► FSR 400: R = k·F^(−m) above the break force, open-ish below it, part-to-part spread,
     press-to-press repeatability, hysteresis on unloading, creep under a held load
     (+2 % conductance per decade of seconds since the press began), read noise
     (fsr_open → R = ∞)
  ─► divider V_out = V+ · R_M / (R_M + R)  (+ extra_noise) ─► `adc_voltage()` [V].
The chip emulators quantise `adc_voltage()`; `quantize_mcp3008` / `quantize_ads1115` do the same
for tests. The pad force is the normal force at the platform centre (where the FSR sits); the
tilt's effect on the contact is neglected.

The part's constants are drawn once from the seed; `true_params` exposes them so tests can compare
a calibration with the truth. All randomness comes from one numpy Generator (reproducible runs).

The finger (stiffness, damping, contact gap, its own motion) and the FSR's creep are drawn per
thimble by :func:`draw_finger` from ``FINGER_RANGES`` unless set (the emulator's config fields,
``[hardware.emulator]``); the host never sees them: it learns the finger only through the FSR.
Ranges: a fingertip pad is soft at first contact and stiffens with indentation, about
0.25–2 N/mm over the first millimetres, so the stiffness is drawn log-uniform in 250–2000 N/m;
damping 0.5–3 N·s/m; the platform's travel to first contact (how deep the finger sits in the
thimble) 0.2–1.0 mm; the operator's own slow pressing motion 0–0.1 mm at 0.1–0.5 Hz; FSR creep
0–5 % of conductance per decade of time (the FSR 400 data sheet gives < 5 % per log10(time)
under a constant load) and part-to-part spread ±6 % on the force law (its single-batch
part-to-part repeatability).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pi_thimble.kinematics import (
    FkResult,
    PlatformGeometry,
    Pose,
    forward_kinematics,
    rest_lengths,
    rest_pulses,
)

SERVO_SPEED_RAD_S = math.radians(60.0) / 0.1  # typical micro servo: 0.1 s per 60° [rad/s]


@dataclass(frozen=True)
class ServoParams:
    """Hobby servo behaviour."""

    speed_rad_s: float = SERVO_SPEED_RAD_S  # horn speed limit [rad/s]
    deadband_us: float = 3.0  # pulse changes smaller than this are ignored [µs]
    frame_s: float = 0.02  # pulses take effect at 50 Hz frame boundaries [s]
    pulse_min_us: float = 500.0  # the servo's own travel limits [µs]
    pulse_max_us: float = 2500.0


@dataclass(frozen=True)
class FsrParams:
    """FSR 400 and divider (docs/hardware.md). Nominal values; the part is drawn with the
    spreads."""

    k_ohm: float = 10_000.0  # R at 1 N, R = k·F^(−m) [Ω·N^m]
    m: float = 1.0  # power-law exponent [-]
    k_spread: float = 0.06  # part to part, uniform ±6 % on k [-]
    m_spread: float = 0.03  # part to part, uniform ±3 % on m [-]
    repeatability: float = 0.02  # press to press, ±2 % (2σ) on conductance [-]
    read_noise: float = 0.003  # sample to sample, σ on conductance [-]
    hysteresis: float = 0.10  # conductance +10 % on the unloading branch [-]
    hysteresis_width_n: float = 0.5  # force change over which the branch switches [N]
    drift_per_decade: float = 0.02  # creep under load: conductance +2 % per decade of time [-]
    break_force_n: float = 0.2  # below: no conduction to speak of [N]
    r_open_ohm: float = 1.0e7  # resistance below the break force [Ω] (datasheet: > 10 MΩ)
    r_m_ohm: float = 10_000.0  # divider resistor [Ω]
    v_supply: float = 3.3  # divider supply [V]


@dataclass(frozen=True)
class FingerParams:
    """The finger pad as a spring-damper beyond a contact gap, moving on its own."""

    stiffness_n_m: float = 500.0  # 0.5 N/mm (k_t = 2 mm/N) [N/m]
    contact_gap_m: float = 0.0005  # platform displacement at first contact [m]
    damping_n_s_m: float = 0.0  # [N·s/m]
    motion_m: float = 0.0  # amplitude of the finger's own motion into the platform [m]
    motion_hz: float = 0.2  # its frequency [Hz]
    motion_phase: float = 0.0  # its phase [rad]


#: documented ranges the emulated finger and FSR creep are drawn from (lo, hi, "log"|"lin")
FINGER_RANGES: dict[str, tuple[float, float, str]] = {
    "stiffness_n_m": (250.0, 2000.0, "log"),
    "damping_n_s_m": (0.5, 3.0, "lin"),
    "contact_gap_m": (0.0002, 0.0010, "lin"),
    "motion_m": (0.0, 0.0001, "lin"),
    "motion_hz": (0.1, 0.5, "lin"),
    "drift_per_decade": (0.0, 0.05, "lin"),
}


def draw_finger(seed: int, **given: float) -> tuple[FingerParams, float]:
    """The finger of one thimble and its FSR's creep per decade, drawn from ``FINGER_RANGES``
    by ``seed`` (a generator of its own, so the FSR part and the noise draw as before); a value
    in ``given`` that is >= 0 is used as is (keys as in FINGER_RANGES)."""
    rng = np.random.default_rng([int(seed), 0xF1])
    out: dict[str, float] = {}
    for key, (lo, hi, kind) in FINGER_RANGES.items():
        u = float(rng.uniform())  # always drawn, so a set field does not shift the others
        v = given.get(key)
        if v is not None and v >= 0.0:
            out[key] = float(v)
        elif kind == "log":
            out[key] = math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        else:
            out[key] = lo + u * (hi - lo)
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    finger = FingerParams(stiffness_n_m=out["stiffness_n_m"], contact_gap_m=out["contact_gap_m"],
                          damping_n_s_m=out["damping_n_s_m"], motion_m=out["motion_m"],
                          motion_hz=out["motion_hz"], motion_phase=phase)
    return finger, out["drift_per_decade"]


@dataclass(frozen=True)
class FsrTruth:
    """The emulated part's constants, and the calibration they imply (F = a·G^n)."""

    k_ohm: float
    m: float
    a: float  # = k^(1/m) [N/S^n]
    n: float  # = 1/m [-]
    break_force_n: float
    r_open_ohm: float
    r_m_ohm: float
    v_supply: float


@dataclass
class PhysicsFaults:
    """Fault switches (the same names as pi_thimble.config.FaultSwitches)."""

    stuck_servo: int = -1  # index 0..2 of a servo that no longer moves, -1: none
    fsr_open: bool = False  # FSR lead open: R = ∞, the node reads 0 V
    extra_noise: float = 0.0  # extra noise on the ADC input, σ [V]
    finger_removed: bool = False  # no finger in the thimble: no contact force


class ScalarFk:
    """Forward kinematics of one geometry in plain floats, for the physics' step.

    The same model and the same Newton iteration as :func:`pi_thimble.kinematics.
    forward_kinematics` (wire lengths L_i = |R_x(α) R_y(β) p_i + (0, 0, h + d) − a_i|, Newton
    steps with up to 4 halvings, stop at max |L − L_target| ≤ tol), without numpy's per-call
    overhead on 3-vectors. Where a Newton step does not reduce the residual or the Jacobian is
    singular, it hands the whole solve to the kinematics module (Levenberg–Marquardt fallback),
    so hard cases give exactly that function's answer.
    """

    def __init__(self, g: PlatformGeometry) -> None:
        self.g = g
        vp, ab = g.vertices_p(), g.anchors_b()  # (3, 3) each
        self._p = tuple((float(r[0]), float(r[1]), float(r[2])) for r in vp)
        self._a = tuple((float(r[0]), float(r[1]), float(r[2])) for r in ab)
        self._h = float(g.rest_height_m)
        rl = rest_lengths(g)
        r = float(g.spool_radius_m)
        self._rest = tuple(float(x) for x in rl)
        self._zero = tuple(float(x) for x in g.zero_angle_rad)
        self._r = r
        self._dir = tuple(float(x) for x in g.direction)

    def lengths_from_horns(self, horns: Sequence[float]) -> tuple[float, float, float]:
        """Wire lengths [m] for horn angles ψ [rad] (φ = direction·ψ; angles_to_lengths)."""
        rest, r, zero, dr = self._rest, self._r, self._zero, self._dir
        return (rest[0] - r * (dr[0] * horns[0] - zero[0]),
                rest[1] - r * (dr[1] * horns[1] - zero[1]),
                rest[2] - r * (dr[2] * horns[2] - zero[2]))

    def _residual(self, q: tuple[float, float, float], t: Sequence[float],
                  jac: bool) -> tuple[list[float], list[list[float]] | None]:
        alpha, beta, d = q
        ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
        z0 = self._h + d
        res = [0.0, 0.0, 0.0]
        rows: list[list[float]] | None = [] if jac else None
        for i in range(3):
            px, py, pz = self._p[i]
            ax, ay, az = self._a[i]
            wx = cb * px + sb * pz - ax
            wy = sa * sb * px + ca * py - sa * cb * pz - ay
            wz = -ca * sb * px + sa * py + ca * cb * pz + z0 - az
            n = math.sqrt(wx * wx + wy * wy + wz * wz)
            res[i] = n - t[i]
            if rows is not None:
                ux, uy, uz = wx / n, wy / n, wz / n
                da = (uy * (ca * sb * px - sa * py - ca * cb * pz)
                      + uz * (sa * sb * px + ca * py - sa * cb * pz))
                db = (ux * (-sb * px + cb * pz) + uy * (sa * cb * px + sa * sb * pz)
                      + uz * (-ca * cb * px - ca * sb * pz))
                rows.append([da, db, uz])
        return res, rows

    def solve(self, lengths: Sequence[float], guess: Sequence[float],
              tol_m: float = 1e-12, max_iter: int = 30) -> FkResult:
        """Wire lengths [m] → pose, warm-started from ``guess`` (see the class doc)."""
        t = (float(lengths[0]), float(lengths[1]), float(lengths[2]))
        q = (float(guess[0]), float(guess[1]), float(guess[2]))
        if not all(map(math.isfinite, t + q)):
            return forward_kinematics(self.g, t, guess=guess, tol_m=tol_m, max_iter=max_iter)
        res, _ = self._residual(q, t, False)
        cost = res[0] * res[0] + res[1] * res[1] + res[2] * res[2]
        it = 0
        while max(abs(res[0]), abs(res[1]), abs(res[2])) > tol_m:
            if it >= max_iter:
                break
            it += 1
            _, jm = self._residual(q, t, True)
            assert jm is not None
            step = _solve3(jm, res)
            if step is None:
                return forward_kinematics(self.g, t, guess=guess, tol_m=tol_m,
                                          max_iter=max_iter)
            scale, accepted = 1.0, False
            for _ in range(4):
                q_new = (q[0] - scale * step[0], q[1] - scale * step[1], q[2] - scale * step[2])
                res_new, _ = self._residual(q_new, t, False)
                c_new = res_new[0] * res_new[0] + res_new[1] * res_new[1] + res_new[2] * res_new[2]
                if c_new < cost:
                    accepted = True
                    break
                scale *= 0.5
            if not accepted:  # Newton stalls: the kinematics module's LM path decides
                return forward_kinematics(self.g, t, guess=guess, tol_m=tol_m,
                                          max_iter=max_iter)
            q, res, cost = q_new, res_new, c_new
        err = max(abs(res[0]), abs(res[1]), abs(res[2]))
        if err > tol_m:  # out of iterations
            return forward_kinematics(self.g, t, guess=guess, tol_m=tol_m, max_iter=max_iter)
        two_pi = 2.0 * math.pi
        pose = Pose((q[0] + math.pi) % two_pi - math.pi, (q[1] + math.pi) % two_pi - math.pi,
                    q[2])
        return FkResult(pose, err <= max(tol_m, 1e-9), it, err)


def _solve3(m: list[list[float]], b: list[float]) -> tuple[float, float, float] | None:
    """x with m·x = b for a 3 × 3 m (Cramer's rule); None when m is near singular."""
    (a11, a12, a13), (a21, a22, a23), (a31, a32, a33) = m
    c11 = a22 * a33 - a23 * a32
    c12 = a23 * a31 - a21 * a33
    c13 = a21 * a32 - a22 * a31
    det = a11 * c11 + a12 * c12 + a13 * c13
    scale = max(abs(a11), abs(a12), abs(a13), abs(a21), abs(a22), abs(a23), abs(a31), abs(a32),
                abs(a33))
    if not math.isfinite(det) or abs(det) <= 1e-12 * scale**3:
        return None
    b1, b2, b3 = b
    x1 = (b1 * c11 + b2 * (a13 * a32 - a12 * a33) + b3 * (a12 * a23 - a13 * a22)) / det
    x2 = (b1 * c12 + b2 * (a11 * a33 - a13 * a31) + b3 * (a13 * a21 - a11 * a23)) / det
    x3 = (b1 * c13 + b2 * (a12 * a31 - a11 * a32) + b3 * (a11 * a22 - a12 * a21)) / det
    return x1, x2, x3


class ServoModel:
    """One servo: the latest pulse is latched at each frame boundary (if it differs from the
    current target by more than the deadband), and the horn moves toward the target at the speed
    limit. Horn angle ψ = (pulse − center_us)·rad_per_us [rad]."""

    def __init__(self, params: ServoParams, center_us: float, rad_per_us: float,
                 initial_pulse_us: float, phase_s: float = 0.0) -> None:
        self.params = params
        self.center_us = center_us
        self.rad_per_us = rad_per_us
        p = self._clip(initial_pulse_us)
        self.target_pulse_us = p
        self.angle_rad = (p - center_us) * rad_per_us
        self.stuck = False
        self._line_pulse_us: float | None = None  # what the controller currently sends
        self._next_frame_s = phase_s
        self._t = 0.0

    def _clip(self, pulse: float) -> float:
        return min(max(pulse, self.params.pulse_min_us), self.params.pulse_max_us)

    def set_pulse(self, pulse_us: float | None) -> None:
        """The pulse on the signal line (None: no pulses; the servo keeps its position)."""
        if pulse_us is None or not math.isfinite(pulse_us):
            self._line_pulse_us = None
        else:
            self._line_pulse_us = float(pulse_us)

    @property
    def pulse_equivalent_us(self) -> float:
        """The pulse that corresponds to the horn's current angle [µs]."""
        return self.center_us + self.angle_rad / self.rad_per_us

    def _move(self, dt: float) -> None:
        if self.stuck or dt <= 0.0:
            return
        target = (self.target_pulse_us - self.center_us) * self.rad_per_us
        err = target - self.angle_rad
        max_step = self.params.speed_rad_s * dt
        self.angle_rad = target if abs(err) <= max_step else self.angle_rad + math.copysign(
            max_step, err)

    def step(self, dt: float) -> None:
        """Advance dt [s]: move, latching pulses at every frame boundary inside the interval."""
        t_end = self._t + dt
        while self._next_frame_s <= t_end:
            self._move(self._next_frame_s - self._t)
            self._t = self._next_frame_s
            if self._line_pulse_us is not None:
                p = self._clip(self._line_pulse_us)
                if abs(p - self.target_pulse_us) > self.params.deadband_us:
                    self.target_pulse_us = p
            self._next_frame_s += self.params.frame_s
        self._move(t_end - self._t)
        self._t = t_end


def quantize_mcp3008(v: float, vref: float = 3.3) -> int:
    """10-bit code of the MCP3008: floor(1024·V/V_REF) clipped to 0..1023."""
    if not math.isfinite(v):
        return 0
    return int(min(max(math.floor(1024.0 * v / vref), 0), 1023))


def quantize_ads1115(v: float, pga_v: float = 4.096) -> int:
    """16-bit code of the ADS1115 (single-ended, so ≥ 0): round(32768·V/FS) clipped."""
    if not math.isfinite(v):
        return 0
    return int(min(max(round(32768.0 * v / pga_v), -32768), 32767))


class ThimblePhysics:
    """One thimble: servos, platform, finger, FSR and divider.

    geometry: the device's PlatformGeometry (default: the default geometry);
    fsr_params: nominal FSR and divider (FsrParams()); seed: for the part draw and all noise.
    """

    def __init__(self, geometry: PlatformGeometry | None = None,
                 fsr_params: FsrParams | None = None, seed: int = 0,
                 finger: FingerParams | None = None, servo: ServoParams | None = None) -> None:
        self.geometry = geometry if geometry is not None else PlatformGeometry()
        self.fsr_params = fsr_params if fsr_params is not None else FsrParams()
        self.finger = finger if finger is not None else FingerParams()
        self.servo_params = servo if servo is not None else ServoParams()
        self.rng = np.random.default_rng(seed)
        fp = self.fsr_params
        k = fp.k_ohm * (1.0 + fp.k_spread * self.rng.uniform(-1.0, 1.0))
        m = fp.m * (1.0 + fp.m_spread * self.rng.uniform(-1.0, 1.0))
        self._truth = FsrTruth(k_ohm=k, m=m, a=k ** (1.0 / m), n=1.0 / m,
                               break_force_n=fp.break_force_n, r_open_ohm=fp.r_open_ohm,
                               r_m_ohm=fp.r_m_ohm, v_supply=fp.v_supply)
        g = self.geometry
        p0 = rest_pulses(g)
        self.servos = [ServoModel(self.servo_params, g.center_us[i], g.rad_per_us, float(p0[i]))
                       for i in range(3)]
        self.faults = PhysicsFaults()
        self.t = 0.0
        self.pose = Pose(0.0, 0.0, 0.0)
        self.fk_converged = True
        self._fk = ScalarFk(self.geometry)
        self._fk_horns: tuple[float, float, float] | None = None  # input of the last FK solve
        self.force_n = 0.0  # true normal force on the FSR [N]
        self._known_force_n: float | None = None
        self._hyst_state = 0.0  # 0: loading branch, 1: unloading branch
        self._press_factor = 1.0
        self._press_t0 = 0.0  # when the current press began [s]
        self._prev_force_n = 0.0
        self._prev_delta: float | None = None
        self._t_prev_delta = 0.0
        #: the pad's indentation δ = d + x_f − gap at the last step [m] (≤ 0: no contact;
        #: NaN without a finger: removed, or a calibration weight on the FSR)
        self.indent_m = 0.0

    # -- configuration --------------------------------------------------------------------

    @property
    def true_params(self) -> FsrTruth:
        return self._truth

    def set_known_force(self, force_n: float | None) -> None:
        """Calibration rig: a known weight [N] rests on the FSR (None: back to the finger).

        Another weight is another placement: the one before is lifted off, so the FSR starts
        a fresh press (its own repeatability draw, the loading branch, no creep yet)."""
        new = None if force_n is None else max(0.0, float(force_n))
        if new is not None and new != self._known_force_n:
            self._prev_force_n = 0.0
        self._known_force_n = new
        self._update_force()

    def set_fault(self, name: str, value: bool | int | float) -> None:
        """Switch a fault by name (see PhysicsFaults)."""
        if not hasattr(self.faults, name):
            raise ValueError(f"fault {name!r} not known; allowed: stuck_servo, fsr_open, "
                             "extra_noise, finger_removed")
        setattr(self.faults, name, type(getattr(self.faults, name))(value))
        for i, s in enumerate(self.servos):
            s.stuck = i == self.faults.stuck_servo
        if name == "finger_removed":
            self._update_force()

    # -- dynamics -------------------------------------------------------------------------

    def step(self, dt: float, pulses_us: Sequence[float | None] | None) -> None:
        """Advance dt [s] with these pulses on the three signal lines [µs] (None: no pulse)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt = {dt!r} not allowed; allowed: a finite time >= 0 [s]")
        for i, s in enumerate(self.servos):
            s.stuck = i == self.faults.stuck_servo
            s.set_pulse(None if pulses_us is None else pulses_us[i])
            s.step(dt)
        self.t += dt
        horns = (self.servos[0].angle_rad, self.servos[1].angle_rad, self.servos[2].angle_rad)
        if horns == self._fk_horns and self.fk_converged:
            # the horns did not move since the last (converged) solve: same pose
            self._update_force()
            return
        fk = self._fk.solve(self._fk.lengths_from_horns(horns), self.pose)
        self.fk_converged = fk.converged
        self._fk_horns = horns if fk.converged else None
        # Lengths that no pose reaches exactly (a stuck servo, say) leave a wire slack: take the
        # least-squares pose while it is within 1 mm of every wire, else hold the last pose.
        if fk.converged or fk.residual_m < 1e-3:
            self.pose = fk.pose
        self._update_force()

    def _update_force(self) -> None:
        if self._known_force_n is not None:
            f = self._known_force_n
            self.indent_m = math.nan
        elif self.faults.finger_removed:
            f = 0.0
            self._prev_delta = None
            self.indent_m = math.nan
        else:
            f = self._finger_force()
        fp = self.fsr_params
        prev = self._prev_force_n
        df = f - prev
        w = min(1.0, abs(df) / fp.hysteresis_width_n)
        if df < 0.0:
            self._hyst_state += (1.0 - self._hyst_state) * w
        elif df > 0.0:
            self._hyst_state -= self._hyst_state * w
        if prev < fp.break_force_n <= f:  # a new press: its own repeatability draw
            self._press_factor = 1.0 + 0.5 * fp.repeatability * float(self.rng.standard_normal())
            self._hyst_state = 0.0
            self._press_t0 = self.t
        self._prev_force_n = f
        self.force_n = f

    def finger_offset_m(self) -> float:
        """The finger's own motion into the platform now [m]."""
        fg = self.finger
        if fg.motion_m <= 0.0:
            return 0.0
        return fg.motion_m * math.sin(2.0 * math.pi * fg.motion_hz * self.t + fg.motion_phase)

    @property
    def moving_finger(self) -> bool:
        """The pad force changes with time even while the platform holds still."""
        return self.finger.motion_m > 0.0

    def _finger_force(self) -> float:
        fg = self.finger
        delta = self.pose.d + self.finger_offset_m() - fg.contact_gap_m
        prev, t_prev = self._prev_delta, self._t_prev_delta
        self._prev_delta, self._t_prev_delta = delta, self.t
        self.indent_m = delta
        if delta <= 0.0:
            return 0.0
        rate = 0.0
        if prev is not None and self.t > t_prev:
            rate = (delta - max(prev, 0.0)) / (self.t - t_prev)
        return max(0.0, fg.stiffness_n_m * delta + fg.damping_n_s_m * rate)

    # -- sensing --------------------------------------------------------------------------

    def fsr_resistance(self, noisy: bool = False) -> float:
        """R_FSR [Ω] now (noise-free unless noisy=True); inf with fsr_open."""
        if self.faults.fsr_open:
            return math.inf
        tr = self._truth
        f = self.force_n
        if f < tr.break_force_n:
            return tr.r_open_ohm
        g = f**tr.m / tr.k_ohm  # conductance on the loading branch [S]
        g *= self._press_factor * (1.0 + self.fsr_params.hysteresis * self._hyst_state)
        g *= 1.0 + self.fsr_params.drift_per_decade * math.log10(1.0 + (self.t - self._press_t0))
        if noisy:
            g *= 1.0 + self.fsr_params.read_noise * float(self.rng.standard_normal())
        return 1.0 / max(g, 1e-12)

    def fsr_reading_n(self) -> float:
        """The force the FSR's conductance stands for now on the part's own loading-branch law
        F = (k·G)^(1/m), noise-free [N]: what a perfect calibration reads (creep, hysteresis
        and the press's repeatability included); 0 when it does not conduct."""
        r = self.fsr_resistance()
        tr = self._truth
        if math.isinf(r) or self.force_n < tr.break_force_n:
            return 0.0
        return float((tr.k_ohm / r) ** (1.0 / tr.m))

    def adc_voltage(self) -> float:
        """One sample of the divider node [V], clipped to [0, V+]; draws fresh noise."""
        tr = self._truth
        r = self.fsr_resistance(noisy=True)
        v = 0.0 if math.isinf(r) else tr.v_supply * tr.r_m_ohm / (tr.r_m_ohm + r)
        if self.faults.extra_noise > 0.0:
            v += self.faults.extra_noise * float(self.rng.standard_normal())
        return min(max(v, 0.0), tr.v_supply)

    def status(self) -> dict[str, object]:
        """A JSON-friendly snapshot (for a status file or a log)."""
        return {
            "t": self.t, "alpha": self.pose.alpha, "beta": self.pose.beta, "d": self.pose.d,
            "force_n": self.force_n, "fk_converged": self.fk_converged,
            "servo_pulse_us": [s.pulse_equivalent_us for s in self.servos],
            "faults": {"stuck_servo": self.faults.stuck_servo, "fsr_open": self.faults.fsr_open,
                       "extra_noise": self.faults.extra_noise,
                       "finger_removed": self.faults.finger_removed},
        }


__all__ = [
    "FINGER_RANGES", "draw_finger", "FingerParams", "FsrParams", "FsrTruth", "PhysicsFaults",
    "ServoModel", "ServoParams",
    "ThimblePhysics", "quantize_ads1115", "quantize_mcp3008",
]
