"""A scripted operator that picks and places a virtual object with M fingertips.

Sec. III.A: the operator's fingertips x_i^h grasp a virtual object (the smallest sphere
through them). This source moves the sphere's centre along a pick-and-place path and changes
its diameter (the aperture, thumb-to-index distance for M = 2) to grasp:

    approach -> close -> lift -> carry -> place -> open -> done

Position segments are minimum-jerk (zero velocity and acceleration at both ends). A small
physiological tremor (8-12 Hz, about 0.2-0.5 mm RMS, seeded) is added to every fingertip.

The squeeze is regulated like a person who closes until the thimbles press with the force
they expect: the session calls `feedback(forces_n)` with the FSR-measured finger forces [N];
the operator perceives F_p = mean(forces) / feedback_scale (feedback_scale = s_h of (31), the
rendered/robot force ratio, so F_p is the internal force it "feels" through the mapping) and
drives the aperture rate with a PI law toward `target_force_n` (12 N, the paper's operator's
mean internal force), through a first-order motor lag and a rate limit:

    e = F_target - F_p;   u* = clip(k_p e + k_i ∫e dt, ±u_max);   u' = (u* - u) / τ_m;
    da/dt = -u   (u > 0 closes)

A long hold (``hold_s``, ``--hold S`` of ``experiment iv``, ``demo`` and ``run``): at the top of
the lift the operator holds the object still for ``hold_s`` more seconds, squeezing to the same
target, before it carries it; the phase stays ``lift`` (so the hold is in the manipulation
window the reports judge), and every later phase starts that much later.

The lift waits for the squeeze to settle: the close phase lasts until the perceived internal
force has stayed within ``settle_tol_n`` of the target for ``settle_hold_s`` (a person does not
lift before the grip feels right), at most ``settle_max_s`` longer than planned; every later
phase starts that much later (``settle_wait_s``). Without feedback there is nothing to wait
for. Without feedback (none received yet) the aperture follows a nominal minimum-jerk close from
`aperture_open` to `aperture_grasp`. If feedback stops after it was received, the aperture is
held (the hand keeps its grip). Time advances on a fixed grid of 1/rate_hz, so the result is
deterministic whatever the caller's timing: `step(t)` integrates up to t. With threaded=True a
background thread calls step(clock()) at rate_hz; with threaded=False the session steps it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from host.operators.backends import OperatorContext, ScriptedSpec
from host.operators.base import (
    HandPose,
    OperatorConfigError,
    OperatorSample,
    OperatorSource,
    default_finger_names,
)

log = logging.getLogger(__name__)

PHASES: tuple[str, ...] = ("approach", "close", "lift", "carry", "place", "open")
DONE = "done"
GRASP_PHASES = frozenset({"close", "lift", "carry", "place"})


@dataclass(frozen=True)
class PhaseDurations:
    """Duration of each phase [s]."""

    approach: float = 2.0
    close: float = 3.0
    lift: float = 2.0
    carry: float = 3.0
    place: float = 2.0
    open: float = 1.5

    def as_tuple(self) -> tuple[float, ...]:
        return tuple(getattr(self, p) for p in PHASES)


@dataclass(frozen=True)
class ScriptedParams:
    """Parameters of the scripted operator (world frame, SI units)."""

    n_fingers: int = 2  # M >= 2 fingertips
    finger_names: tuple[str, ...] | None = None  # default thumb, index, middle, ...
    rate_hz: float = 100.0  # [Hz] tracking rate (mocap-like)
    start_position: tuple[float, float, float] = (0.45, 0.0, 0.13)  # [m] centre at t = 0
    pick_position: tuple[float, float, float] = (0.45, 0.0, 0.10)  # [m] centre when grasping
    place_position: tuple[float, float, float] = (0.55, 0.05, 0.10)  # [m] centre when placed
    lift_height: float = 0.08  # [m] lift above pick/place before and after carrying
    grasp_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)  # thumb -> index direction
    aperture_open: float = 0.09  # [m] fingertip spread (virtual object diameter) when open
    aperture_grasp: float = 0.07  # [m] nominal closed spread (open loop, no feedback)
    aperture_min: float = 0.02  # [m] the regulator never closes further
    durations: PhaseDurations = field(default_factory=PhaseDurations)
    target_force_n: float = 12.0  # [N] internal force the operator aims to feel
    feedback_scale: float = 4.7 / 30.0  # finger force / internal force (s_h of (31)); > 0
    kp: float = 0.008  # [m/s per N] proportional gain, aperture rate per force error
    ki: float = 0.001  # [m/s^2 per N] integral gain
    max_aperture_rate: float = 0.03  # [m/s] fastest closing/opening by the regulator
    motor_lag_s: float = 0.05  # [s] first-order lag of the finger motion (human-like)
    feedback_timeout_s: float = 0.25  # [s] feedback older than this counts as absent
    tremor_rms_m: float = 0.25e-3  # [m] tremor RMS per axis and finger (0 disables)
    tremor_band_hz: tuple[float, float] = (8.0, 12.0)  # [Hz] physiological tremor band
    tremor_components: int = 4  # sinusoids per axis
    hand_pose: bool = True  # also report a hand frame (centre, fixed orientation)
    seed: int = 0  # tremor seed
    #: the lift waits until the perceived force has been within this of the target [N] ...
    settle_tol_n: float = 1.0
    settle_hold_s: float = 0.5  # ... for this long [s] ...
    settle_max_s: float = 4.0  # ... at most this long after the planned end of close [s]
    #: the object held still at the top of the lift this much longer [s] (phase "lift")
    hold_s: float = 0.0

    def __post_init__(self) -> None:
        if int(self.n_fingers) != self.n_fingers or self.n_fingers < 2:
            raise OperatorConfigError("n_fingers", self.n_fingers, "an integer >= 2")
        if self.finger_names is not None and len(self.finger_names) != self.n_fingers:
            raise OperatorConfigError("finger_names", self.finger_names,
                                      f"{self.n_fingers} names")
        if not self.rate_hz > 0:
            raise OperatorConfigError("rate_hz", self.rate_hz, "> 0 Hz")
        if not 0 < self.aperture_min <= self.aperture_grasp <= self.aperture_open:
            raise OperatorConfigError(
                "aperture_*", (self.aperture_min, self.aperture_grasp, self.aperture_open),
                "0 < aperture_min <= aperture_grasp <= aperture_open [m]")
        if any(not d > 0 for d in self.durations.as_tuple()):
            raise OperatorConfigError("durations", self.durations, "every phase > 0 s")
        if not self.feedback_scale > 0:
            raise OperatorConfigError("feedback_scale", self.feedback_scale, "> 0")
        if self.kp < 0 or self.ki < 0 or not self.max_aperture_rate > 0:
            raise OperatorConfigError("kp/ki/max_aperture_rate",
                                      (self.kp, self.ki, self.max_aperture_rate),
                                      "kp, ki >= 0 and max_aperture_rate > 0")
        if not self.motor_lag_s > 0 or not self.feedback_timeout_s > 0:
            raise OperatorConfigError("motor_lag_s/feedback_timeout_s",
                                      (self.motor_lag_s, self.feedback_timeout_s), "> 0 s")
        if self.tremor_rms_m < 0 or not 0 < self.tremor_band_hz[0] <= self.tremor_band_hz[1]:
            raise OperatorConfigError("tremor", (self.tremor_rms_m, self.tremor_band_hz),
                                      "rms >= 0 m, 0 < f_lo <= f_hi [Hz]")
        if (not self.settle_tol_n > 0 or self.settle_hold_s < 0 or self.settle_max_s < 0
                or not all(math.isfinite(x) for x in (self.settle_tol_n, self.settle_hold_s,
                                                      self.settle_max_s))):
            raise OperatorConfigError("settle_tol_n/settle_hold_s/settle_max_s",
                                      (self.settle_tol_n, self.settle_hold_s,
                                       self.settle_max_s),
                                      "tol > 0 N, hold and max >= 0 s, all finite")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise OperatorConfigError("hold_s", self.hold_s, "a finite number >= 0 s")
        axis = np.asarray(self.grasp_axis, dtype=float)
        if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
            raise OperatorConfigError("grasp_axis", self.grasp_axis, "a non-zero 3-vector")

    @property
    def names(self) -> tuple[str, ...]:
        return self.finger_names or default_finger_names(self.n_fingers)

    @property
    def timeline(self) -> PhaseDurations:
        """The phases as the script runs them: ``durations`` with the lift ``hold_s`` longer
        (its motion takes ``durations.lift``, then the object is held still)."""
        if self.hold_s == 0:
            return self.durations
        return replace(self.durations, lift=self.durations.lift + self.hold_s)

    @property
    def total_duration(self) -> float:
        """Duration of the whole script [s] (the hold included)."""
        return float(sum(self.timeline.as_tuple()))


# ---------------------------------------------------------------- pure functions

def min_jerk(s: float | np.ndarray) -> float | np.ndarray:
    """Minimum-jerk profile 10s^3 - 15s^4 + 6s^5 on s in [0, 1] (clipped)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def phase_at(tau: float, durations: PhaseDurations) -> tuple[str, float]:
    """(phase name, fraction in [0, 1]) at script time tau [s] from the start."""
    start = 0.0
    for name, d in zip(PHASES, durations.as_tuple(), strict=True):
        if tau < start + d:
            return name, max(0.0, (tau - start) / d)
        start += d
    return DONE, 1.0


def centre_waypoints(p: ScriptedParams) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(from, to) centre positions [m] of each phase, including "done"."""
    start = np.asarray(p.start_position, float)
    pick = np.asarray(p.pick_position, float)
    place = np.asarray(p.place_position, float)
    up = np.array([0.0, 0.0, p.lift_height])
    return {"approach": (start, pick), "close": (pick, pick), "lift": (pick, pick + up),
            "carry": (pick + up, place + up), "place": (place + up, place),
            "open": (place, place), DONE: (place, place)}


def centre_at(tau: float, p: ScriptedParams) -> np.ndarray:
    """Planned virtual-object centre (3,) [m] at script time tau [s] (no tremor)."""
    name, s = phase_at(tau, p.timeline)
    if name == "lift" and p.hold_s > 0:  # the lift's motion, then the hold at its top
        s = min(1.0, s * p.timeline.lift / p.durations.lift)
    a, b = centre_waypoints(p)[name]
    return a + (b - a) * float(min_jerk(s))


def finger_directions(m: int, grasp_axis: Sequence[float]) -> np.ndarray:
    """(M, 3) unit directions from the centre to each fingertip.

    Fingertips sit evenly on a circle in the plane of the grasp axis u and a horizontal w ⊥ u:
    d_i = cos θ_i u + sin θ_i w, θ_i = π + 2π i / M, so for M = 2 the thumb is at -u and the
    index at +u; the virtual object (smallest enclosing sphere) then has radius aperture / 2.
    """
    u = np.asarray(grasp_axis, float)
    u = u / np.linalg.norm(u)
    w = np.cross([0.0, 0.0, 1.0], u)
    if np.linalg.norm(w) < 1e-9:
        w = np.cross([1.0, 0.0, 0.0], u)
    w = w / np.linalg.norm(w)
    th = math.pi + 2.0 * math.pi * np.arange(m) / m  # (M,)
    return np.cos(th)[:, None] * u + np.sin(th)[:, None] * w  # (M, 3)


def fingertips_from(centre: np.ndarray, aperture: float, directions: np.ndarray) -> np.ndarray:
    """(M, 3) fingertip positions [m] for a centre (3,) and an aperture (diameter) [m]."""
    return centre[None, :] + 0.5 * aperture * directions


@dataclass(frozen=True)
class Tremor:
    """A seeded sum-of-sinusoids tremor: amplitude (M, 3, K) [m], freq (M, 3, K) [Hz], phase."""

    amplitude: np.ndarray
    freq_hz: np.ndarray
    phase: np.ndarray

    @staticmethod
    def make(m: int, rms_m: float, band_hz: tuple[float, float], k: int, seed: int) -> Tremor:
        rng = np.random.default_rng(seed)
        freq = rng.uniform(band_hz[0], band_hz[1], size=(m, 3, k))
        phase = rng.uniform(0.0, 2.0 * math.pi, size=(m, 3, k))
        amp = np.full((m, 3, k), rms_m * math.sqrt(2.0 / k))  # RMS of the sum = rms_m
        return Tremor(amp, freq, phase)

    def at(self, tau: float) -> np.ndarray:
        """(M, 3) tremor displacement [m] at time tau [s]."""
        return np.sum(self.amplitude * np.sin(2.0 * math.pi * self.freq_hz * tau + self.phase),
                      axis=2)


@dataclass
class SqueezeState:
    """State of the squeeze regulator: aperture a [m], closing rate u [m/s], integral [N s]."""

    aperture: float
    rate: float = 0.0
    integral: float = 0.0


def squeeze_step(st: SqueezeState, perceived_n: float, dt: float,
                 p: ScriptedParams) -> SqueezeState:
    """One PI step of the aperture-rate regulator (see the module docstring); pure."""
    e = p.target_force_n - perceived_n
    u_raw = p.kp * e + p.ki * st.integral
    u_cmd = float(np.clip(u_raw, -p.max_aperture_rate, p.max_aperture_rate))
    integral = st.integral
    # anti-windup: integrate only while unsaturated, or when the error unwinds saturation
    if u_cmd == u_raw or (u_raw > u_cmd and e < 0) or (u_raw < u_cmd and e > 0):
        integral += e * dt
    rate = st.rate + (u_cmd - st.rate) * min(1.0, dt / p.motor_lag_s)
    a = st.aperture - rate * dt
    if a < p.aperture_min or a > p.aperture_open:
        a = float(np.clip(a, p.aperture_min, p.aperture_open))
        rate = 0.0
    return SqueezeState(a, rate, integral)


#: The scripted operator's squeeze gains in the pick-and-place sessions (``run``, ``demo``,
#: experiment (iv)) [m/s per N], [m/s² per N], [m/s]. The defaults (k_p = 8 mm/s per N) close
#: the force loop through the relative damping D_r (a closing command v_r^d presses at once
#: with D_r s_d v_r^d), a direct loop gain k_p D_r s_d ≈ 6: it oscillates. A person adapts to
#: the device; here k_p = 1 mm/s per N and k_i = 4 mm/s² per N (direct gain ≈ 0.7, poles near
#: −1.2 ± 1.2j rad/s).
PICK_AND_PLACE_GAINS: dict[str, float] = {"kp": 0.001, "ki": 0.004, "max_aperture_rate": 0.01}


# ---------------------------------------------------------------- the source

class ScriptedOperator(OperatorSource):
    """The scripted pick-and-place operator (see the module docstring).

    threaded=True: start() runs a thread that steps at rate_hz on `clock`.
    threaded=False: call step(t) yourself (e.g. with simulated time); the first step sets t0.
    """

    def __init__(self, params: ScriptedParams | None = None, *, threaded: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.params = params or ScriptedParams()
        self._threaded = threaded
        self._clock = clock
        self._dt = 1.0 / self.params.rate_hz
        self._dirs = finger_directions(self.params.n_fingers, self.params.grasp_axis)
        self._tremor = Tremor.make(self.params.n_fingers, self.params.tremor_rms_m,
                                   self.params.tremor_band_hz, self.params.tremor_components,
                                   self.params.seed)
        self._t0: float | None = None
        self._k = -1  # index of the last grid step taken
        self._sq = SqueezeState(self.params.aperture_open)
        self._open_from = self.params.aperture_open
        self._phase = PHASES[0]
        self._fb: tuple[float, float] | None = None  # (perceived force [N], t [s])
        self._fb_ever = False
        self._step_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_t = math.nan
        self._wait = 0.0  # how much later than planned the phases after close start [s]
        self._settled_for = 0.0  # how long the perceived force has been near the target [s]
        self._released = False  # the lift may start (the squeeze settled, or it waited long)

    def describe(self) -> str:
        p = self.params
        return (f"scripted pick-and-place, M={p.n_fingers} ({', '.join(p.names)}), "
                f"{p.rate_hz:g} Hz, {p.total_duration:g} s, target {p.target_force_n:g} N")

    # -- lifecycle
    def _start(self) -> None:
        if self._threaded:
            self._t0 = self._clock()
            self._thread = threading.Thread(target=self._run, name="scripted-operator",
                                            daemon=True)
            self._thread.start()

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        next_t = self._clock()
        while not self._stop.is_set():
            try:
                self.step(self._clock())
            except Exception:  # a bug here must not kill the thread silently
                log.exception("scripted operator step failed")
            next_t += self._dt
            delay = next_t - self._clock()
            if delay < -0.5:  # far behind (suspended): resynchronise
                next_t = self._clock()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    # -- inputs
    def feedback(self, forces_n: Sequence[float] | np.ndarray, t: float | None = None) -> None:
        """The FSR-measured finger forces (M,) [N]; NaN entries are ignored.

        t [s] is the measurement time on this source's clock (default: now, or the last
        stepped time when not threaded).
        """
        f = np.asarray(forces_n, dtype=float).reshape(-1)
        f = f[np.isfinite(f)]
        if f.size == 0:
            return
        perceived = float(np.mean(f)) / self.params.feedback_scale
        if t is None:
            t = self._clock() if self._threaded else self._last_t
        with self._step_lock:
            self._fb = (perceived, float(t) if t is not None else math.nan)
            self._fb_ever = True

    # -- stepping
    def step(self, t: float) -> OperatorSample | None:
        """Advance the script on its 1/rate grid up to time t [s]; returns the latest sample."""
        with self._step_lock:
            if self._t0 is None:
                self._t0 = float(t)
            k_target = int(math.floor((t - self._t0) * self.params.rate_hz + 1e-9))
            sample = None
            while self._k < k_target:
                self._k += 1
                sample = self._advance(self._k)
            self._last_t = float(t)
        if sample is not None:
            self._publish(sample)
        return self.latest()

    def _feedback_fresh(self, t: float) -> float | None:
        if self._fb is None:
            return None
        f, tf = self._fb
        if math.isnan(tf) or t - tf <= self.params.feedback_timeout_s:
            return f
        return None

    def _advance(self, k: int) -> OperatorSample:
        p = self.params
        assert self._t0 is not None
        tau = k * self._dt
        t = self._t0 + tau
        name, s = phase_at(tau - self._wait, p.timeline)
        if name not in ("approach", "close") and not self._released:
            if self._fb_ever and self._wait < p.settle_max_s:
                self._wait += self._dt  # hold the close until the squeeze has settled
                name, s = "close", 1.0
            else:
                self._released = True
        if name != self._phase:
            if name == "open":
                self._open_from = self._sq.aperture
            self._phase = name
        if k > 0:  # the aperture at k = 0 is the initial one
            self._sq = self._aperture_step(name, s, t)
        centre = centre_at(tau - self._wait, p)
        tips = fingertips_from(centre, self._sq.aperture, self._dirs)
        if p.tremor_rms_m > 0:
            tips = tips + self._tremor.at(tau)
        hand = HandPose(centre, np.array([1.0, 0.0, 0.0, 0.0])) if p.hand_pose else None
        return OperatorSample(t=t, fingertips=tips, fingertip_names=p.names,
                              valid_mask=np.ones(p.n_fingers, bool), seq=k, hand_pose=hand,
                              t_rx=t, phase=name)

    def _aperture_step(self, name: str, s: float, t: float) -> SqueezeState:
        p, st = self.params, self._sq
        if name == "approach":
            return SqueezeState(p.aperture_open)
        if name in GRASP_PHASES:
            perceived = self._feedback_fresh(t)
            if perceived is not None:
                near = abs(perceived - p.target_force_n) <= p.settle_tol_n
                self._settled_for = self._settled_for + self._dt if near else 0.0
                if name == "close" and self._settled_for >= p.settle_hold_s - 1e-9:
                    self._released = True
                return squeeze_step(st, perceived, self._dt, p)
            if not self._fb_ever:  # open loop: nominal close, then hold
                if name == "close":
                    a = p.aperture_open + (p.aperture_grasp - p.aperture_open) * float(
                        min_jerk(s))
                    return SqueezeState(a, (st.aperture - a) / self._dt, st.integral)
                return SqueezeState(st.aperture, 0.0, st.integral)
            # feedback lost: keep the grip where it is
            return SqueezeState(st.aperture, 0.0, st.integral)
        # open / done: minimum-jerk back to open
        a = self._open_from + (p.aperture_open - self._open_from) * float(
            min_jerk(s if name == "open" else 1.0))
        return SqueezeState(a, (st.aperture - a) / self._dt, 0.0)

    # -- what the session and evaluation read
    @property
    def phase(self) -> str:
        """The current phase name (approach, close, lift, carry, place, open, done)."""
        return self._phase

    @property
    def done(self) -> bool:
        return self._phase == DONE

    @property
    def aperture(self) -> float:
        """Current fingertip spread (virtual object diameter) [m] without tremor."""
        return self._sq.aperture

    @property
    def perceived_force(self) -> float | None:
        """The force the operator currently feels [N] (feedback / feedback_scale), if any."""
        return None if self._fb is None else self._fb[0]

    @property
    def settle_wait_s(self) -> float:
        """How much longer than planned the close phase lasted, waiting for the squeeze to
        settle [s] (every later phase starts that much later)."""
        return self._wait

    @property
    def t0(self) -> float | None:
        """Script start time [s] on the source clock (None before the first step)."""
        return self._t0

    def planned_object_path(self, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(times (K,) [s from script start], centres (K, 3) [m]) of the planned object path.

        The object is held from the end of "close" to the start of "open"; before that it
        sits at the pick position, after it at the place position. The plan's times: the
        wait for the squeeze to settle (``settle_wait_s``) comes on top.
        """
        p = self.params
        ts = np.arange(0.0, p.total_duration + dt / 2, dt)  # (K,)
        d = p.durations
        t_grasp = d.approach + d.close
        out = np.empty((ts.size, 3))
        for i, tau in enumerate(ts):
            out[i] = centre_at(max(tau, t_grasp), p)
        return ts, out

    @property
    def pick_position(self) -> np.ndarray:
        return np.asarray(self.params.pick_position, float)

    @property
    def place_position(self) -> np.ndarray:
        return np.asarray(self.params.place_position, float)

    @property
    def planned_displacement(self) -> np.ndarray:
        """place - pick (3,) [m]: what the object should move by (for place_error)."""
        return self.place_position - self.pick_position


def open_scripted(spec: ScriptedSpec, ctx: OperatorContext) -> ScriptedOperator:
    """The ``scripted`` back end (host.operators.backends): stepped on the session clock,
    with ``PICK_AND_PLACE_GAINS``, the context's seed and fingertip names."""
    params = ScriptedParams(**{"seed": ctx.seed, **PICK_AND_PLACE_GAINS, **spec.overrides})
    return ScriptedOperator(params, threaded=False)
