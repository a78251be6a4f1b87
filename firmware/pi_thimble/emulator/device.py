"""One emulated thimble: the chip emulators wired to the thimble physics.

The device service's real drivers talk to these chip emulators over the same bus interfaces as
on a Pi (:mod:`pi_thimble.buses`); behind the chips sits :class:`ThimblePhysics`:

- ADC analogue input = ``physics.adc_voltage()`` on the configured channel (0 V elsewhere);
- servo pulses = what the PCA9685 registers / the Maestro targets / the GPIO PWM say now;
- the physics advances on the device's clock, lazily: each ADC conversion first steps the
  physics by the time since the last step (when that is at least ``MIN_STEP_S``), so the
  emulator costs nothing when nobody samples it and needs no thread of its own.

Fault switches (:class:`pi_thimble.config.FaultSwitches`): ``stuck_servo``, ``fsr_open``,
``extra_noise`` and ``finger_removed`` go to the physics, ``bus_error`` to every chip. They are
set at start from the config (``[hardware.emulator.faults]``) or the environment variable
``PI_THIMBLE_EMULATOR_FAULTS`` (JSON, e.g. ``{"fsr_open": true}``), and at run time through the
JSON file ``hardware.emulator.faults_file`` (the whole set of switches; missing keys are off),
which :meth:`EmulatedThimble.poll` re-reads when it changes — so a test can flip faults on a
running service in another process. ``status_file``, when set, receives the physics' status
(pose, true force, faults) as JSON at each poll. The truth file (``truth_file``,
:mod:`pi_thimble.emulator.truth`) gets one row of the finger's true force per published State
(:meth:`EmulatedThimble.record_state`): ground truth for tests and reports, never read back.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pi_thimble.buses import ByteStream, open_serial
from pi_thimble.config import Config, FaultSwitches, parse_faults, truth_path
from pi_thimble.emulator import chips
from pi_thimble.emulator.chips import close_chips
from pi_thimble.emulator.physics import FsrParams, ThimblePhysics, draw_finger
from pi_thimble.emulator.truth import TruthRow, TruthWriter
from pi_thimble.errors import ConfigError
from pi_thimble.kinematics import PlatformGeometry

if TYPE_CHECKING:
    from pi_thimble.emulator.rig import SharedChips

log = logging.getLogger(__name__)

#: path of a file holding one emulated PCA9685's registers, shared by every process that names
#: it (a test of two single-thimble services on one chip; "" or unset: a private chip)
SHARED_PCA9685_ENV = "PI_THIMBLE_EMULATOR_SHARED_PCA9685"
FAULTS_ENV = "PI_THIMBLE_EMULATOR_FAULTS"  #: JSON fault switches at start (overrides config)
MIN_STEP_S = 0.001  #: oversampled reads within this time share one physics step [s]
MAX_STEP_S = 0.5  #: a longer pause (debugger, suspended process) is stepped as this much [s]


class EmulatedThimble:
    """Chip emulators + physics for one config (``cfg.hardware`` chooses the chips).

    Attributes for the hardware backend: ``spi`` (MCP3008), ``i2c`` (ADS1115 and/or PCA9685),
    ``stream`` (a pyserial port on the Maestro pty), ``pwm`` (GPIO PWM). seed: physics seed;
    faults: the switches at start; clock: the device's monotonic clock [s].
    """

    def __init__(self, cfg: Config, seed: int = 0, faults: FaultSwitches | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 shared: SharedChips | None = None) -> None:
        # --- one-Pi rig: ``shared`` owns the chips ---
        self._shared = shared
        # --- end one-Pi rig ---
        self.cfg = cfg
        self.clock = clock
        a, s = cfg.hardware.adc, cfg.hardware.servos
        self.channel = a.channel
        em = cfg.hardware.emulator
        finger, drift = draw_finger(
            seed, stiffness_n_m=em.finger_stiffness_n_m, damping_n_s_m=em.finger_damping_n_s_m,
            contact_gap_m=em.contact_gap_m, motion_m=em.finger_motion_m,
            motion_hz=em.finger_motion_hz, drift_per_decade=em.fsr_drift_per_decade)
        self.physics = ThimblePhysics(
            _built_geometry(cfg.geometry),
            FsrParams(r_m_ohm=cfg.fsr.r_m_ohm, v_supply=cfg.fsr.v_supply,
                      k_spread=em.fsr_part_spread, drift_per_decade=drift),
            seed, finger=finger)
        log.info("emulated finger: stiffness %.0f N/m, damping %.2f N s/m, gap %.2f mm, motion "
                 "%.3f mm at %.2f Hz; FSR spread ±%.0f %%, creep %.1f %%/decade",
                 finger.stiffness_n_m, finger.damping_n_s_m, 1e3 * finger.contact_gap_m,
                 1e3 * finger.motion_m, finger.motion_hz, 100 * em.fsr_part_spread, 100 * drift)
        self._t = clock()
        #: CPU time spent in the physics [s]: steps and analogue samples (benchmarks subtract
        #: it: a Pi has no physics)
        self.physics_cpu_s = 0.0
        self._chips: list[object] = []
        if shared is not None:  # one-Pi rig: the chips are the rig's, this thimble its channels
            self._init_shared(shared)
            return
        self.spi: chips.EmulatedMCP3008 | None = None
        self.i2c = chips.EmulatedI2c()
        self._chips.append(self.i2c)
        self.stream: ByteStream | None = None
        self.pwm: chips.EmulatedGpioPwm | None = None
        self.maestro: chips.MaestroPty | None = None
        self.pca: chips.EmulatedPCA9685 | None = None
        self.adc_chip: chips.EmulatedMCP3008 | chips.EmulatedADS1115
        if a.chip == "mcp3008":
            self.adc_chip = chips.EmulatedMCP3008(vref=a.vref, analog=self._analog)
            self.spi = self.adc_chip
        else:
            self.adc_chip = chips.EmulatedADS1115(analog=self._analog, vdd=a.vref, clock=clock)
            self.i2c.attach(a.i2c_address, self.adc_chip)
        self._chips.append(self.adc_chip)
        self._servo_channels = s.channels
        if s.driver == "pca9685":
            # --- shared chip file (two processes on one emulated PCA9685: unsupported set-up,
            # tested) ---
            shared_file = os.environ.get(SHARED_PCA9685_ENV)
            self.pca = (chips.FileBackedPCA9685(shared_file, clock=clock) if shared_file
                        else chips.EmulatedPCA9685(clock=clock))
            # --- end shared chip file ---
            self.i2c.attach(s.i2c_address, self.pca)
            self._chips.append(self.pca)
            self._pulses: Callable[[], list[float | None]] = self._pca_pulses
        elif s.driver == "maestro":
            self.maestro = chips.MaestroPty()
            self._chips.append(self.maestro)
            self.stream = open_serial(self.maestro.path, s.baud)
            self._pulses = self._maestro_pulses
        else:
            self.pwm = chips.EmulatedGpioPwm()
            self._chips.append(self.pwm)
            self._gpios = s.gpios
            self._pulses = self._gpio_pulses
        self._init_faults(faults)

    # --- one-Pi rig ---------------------------------------------------------------------------
    def _init_shared(self, shared: SharedChips) -> None:
        s = self.cfg.hardware.servos
        self.spi, self.i2c, self.stream, self.pwm = shared.spi, shared.i2c, shared.stream, \
            shared.pwm
        self.maestro, self.pca, self.adc_chip = shared.maestro, shared.pca, shared.adc_chip
        self._chips = list(shared.chips)  # for bus_error; closed by the rig, not here
        self._servo_channels = s.channels
        self._gpios = s.gpios
        self._pulses = {"pca9685": self._pca_pulses, "maestro": self._maestro_pulses,
                        "lgpio": self._gpio_pulses}[s.driver]
        shared.register(self.channel, self._analog)
        self._init_faults(None)

    def _init_faults(self, faults: FaultSwitches | None) -> None:
        cfg = self.cfg
        # --- end one-Pi rig ---
        self.faults = FaultSwitches()
        env = os.environ.get(FAULTS_ENV)
        if env:  # a subprocess can be started with faults already on
            try:
                faults = parse_faults(json.loads(env), path=FAULTS_ENV)
            except ValueError as exc:
                raise ConfigError(FAULTS_ENV, env, f"a JSON object of fault switches ({exc})") \
                    from exc
        self.set_faults(faults if faults is not None else cfg.hardware.emulator.faults)
        em = cfg.hardware.emulator
        self.faults_file = Path(em.faults_file) if em.faults_file else None
        self.status_file = Path(em.status_file) if em.status_file else None
        self._faults_mtime: tuple[int, int] | None = None
        self._closed = False
        truth = truth_path(cfg)
        self.truth: TruthWriter | None = None if truth is None else TruthWriter(
            truth, self._truth_meta())

    def _truth_meta(self) -> dict[str, object]:
        """The truth file's header: the emulated part (what the device never sees)."""
        ph, fg = self.physics, self.physics.finger
        tr = ph.true_params
        return {"device_id": self.cfg.device.id, "seed": self.cfg.hardware.emulator.seed,
                "finger_stiffness_n_m": f"{fg.stiffness_n_m:.6g}",
                "finger_damping_n_s_m": f"{fg.damping_n_s_m:.6g}",
                "contact_gap_m": f"{fg.contact_gap_m:.6g}",
                "finger_motion_m": f"{fg.motion_m:.6g}",
                "finger_motion_hz": f"{fg.motion_hz:.6g}",
                "fsr_k_ohm": f"{tr.k_ohm:.6g}", "fsr_m": f"{tr.m:.6g}",
                "fsr_drift_per_decade": f"{ph.fsr_params.drift_per_decade:.6g}",
                "fsr_hysteresis": f"{ph.fsr_params.hysteresis:.6g}"}

    def record_state(self, seq: int, t_device: float) -> None:
        """The device published the State ``seq`` at ``t_device`` [s]: one truth row (the
        physics as of this period's FSR read; nothing is stepped here)."""
        if self.truth is None:
            return
        c0 = time.thread_time()
        ph = self.physics
        ind = ph.indent_m
        self.truth.write(TruthRow(seq, t_device, ph.t, ph.force_n, ph.fsr_reading_n(),
                                  ph.pose.d, ind, ph.force_n > 0.0 or ind > 0.0))
        self.physics_cpu_s += time.thread_time() - c0

    # ------------------------------------------------------------------ wiring

    def _pca_pulses(self) -> list[float | None]:
        pca = self.pca
        assert pca is not None
        return [pca.pulses_us(ch) for ch in self._servo_channels]

    def _maestro_pulses(self) -> list[float | None]:
        out: list[float | None] = []
        assert self.maestro is not None
        for ch in self._servo_channels:
            t = self.maestro.targets_us(ch)
            out.append(t if t else None)
        return out

    def _gpio_pulses(self) -> list[float | None]:
        pwm = self.pwm
        assert pwm is not None
        return [pwm.pulses_us(g) for g in self._gpios]

    def pulses_us(self) -> list[float | None]:
        """The pulses the chip currently sends on the three servo lines [µs] (None: off)."""
        return self._pulses()

    def advance(self, now: float) -> None:
        """Step the physics to ``now`` [s, device clock] with the chip's current pulses."""
        c0 = time.thread_time()
        self._advance(now)
        self.physics_cpu_s += time.thread_time() - c0

    def _advance(self, now: float) -> None:
        dt = now - self._t
        if dt < MIN_STEP_S:
            return
        self._t = now
        pulses = self._pulses()
        if self._at_rest(pulses):
            return  # nothing moves: the pose and the force stay as they are
        self.physics.step(min(dt, MAX_STEP_S), pulses)

    def _at_rest(self, pulses: list[float | None]) -> bool:
        """All servos at their targets and no new pulse beyond the deadband: a step would not
        change pose or force (saves the forward kinematics while the platform holds still)."""
        ph = self.physics
        if ph._known_force_n is not None or not ph.fk_converged or ph.moving_finger:
            return False
        sp = ph.servo_params
        for srv, p in zip(ph.servos, pulses, strict=True):
            if abs(srv.angle_rad - (srv.target_pulse_us - srv.center_us) * srv.rad_per_us) > 1e-12:
                if not srv.stuck:
                    return False
            if p is not None:
                pc = min(max(p, sp.pulse_min_us), sp.pulse_max_us)
                if abs(pc - srv.target_pulse_us) > sp.deadband_us:
                    return False
        return True

    def _analog(self, channel: int) -> float:
        if channel != self.channel:
            return 0.0
        c0 = time.thread_time()  # physics_cpu_s: the step and the FSR/divider sample
        self._advance(self.clock())
        v = self.physics.adc_voltage()
        self.physics_cpu_s += time.thread_time() - c0
        return v

    # ------------------------------------------------------------------ faults

    def set_faults(self, faults: FaultSwitches) -> None:
        """Apply a whole set of fault switches."""
        for f in dataclasses.fields(FaultSwitches):
            v = getattr(faults, f.name)
            if f.name == "bus_error":
                for chip in self._chips:
                    if hasattr(chip, "bus_error"):
                        chip.bus_error = bool(v)
            else:
                self.physics.set_fault(f.name, v)
        if faults != self.faults:
            log.warning("emulator faults now: %s", _active(faults) or "none")
        self.faults = faults

    def set_fault(self, name: str, value: object) -> None:
        """Switch one fault by name (see FaultSwitches)."""
        d = dataclasses.asdict(self.faults)
        if name not in d:
            raise ConfigError(f"faults.{name}", value, f"one of {sorted(d)}")
        d[name] = value
        self.set_faults(parse_faults(d))

    def poll(self, now: float) -> None:
        """Re-read the faults file if it changed; write the status file. Called at ~10 Hz."""
        if self.faults_file is not None:
            try:
                st = self.faults_file.stat()
                mtime: tuple[int, int] | None = (st.st_mtime_ns, st.st_ino)
            except FileNotFoundError:
                mtime = None
                if self._faults_mtime is not None:
                    self.set_faults(FaultSwitches())
            if mtime is not None and mtime != self._faults_mtime:
                self._load_faults()
            self._faults_mtime = mtime
        if self.status_file is not None:
            self.write_status(now)
        if self.truth is not None:
            self.truth.flush()

    def _load_faults(self) -> None:
        assert self.faults_file is not None
        try:
            data = json.loads(self.faults_file.read_text("utf-8") or "{}")
            self.set_faults(parse_faults(data, path=str(self.faults_file)))
        except (OSError, ValueError, ConfigError) as exc:
            log.error("faults file %s ignored: %s", self.faults_file, exc)

    def status(self) -> dict[str, Any]:
        st = self.physics.status()
        fg = self.physics.finger
        st["finger"] = {"stiffness_n_m": fg.stiffness_n_m, "damping_n_s_m": fg.damping_n_s_m,
                        "contact_gap_m": fg.contact_gap_m, "motion_m": fg.motion_m,
                        "motion_hz": fg.motion_hz}
        st["faults"] = dataclasses.asdict(self.faults)
        st["pulses_us"] = self._pulses()
        return st

    def write_status(self, now: float) -> None:
        assert self.status_file is not None
        st = self.status()
        st["t_device"] = now
        tmp = self.status_file.with_name(self.status_file.name + ".tmp")
        try:
            tmp.write_text(json.dumps(st), "utf-8")
            os.replace(tmp, self.status_file)
        except OSError as exc:
            log.warning("status file %s: %s", self.status_file, exc)

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.truth is not None:
            self.truth.close()
        if self._shared is not None:  # one-Pi rig: the rig closes its chips
            return
        if self.stream is not None:
            self.stream.close()
        close_chips(self._chips)


# --- builder's tools (pi-thimble trim): the emulated unit as built ---------------------------
#: JSON ``{"center_us": [..3], "direction": [..3]}``: the emulated unit's real servo centres and
#: mounting directions, which may differ from the config's (what `pi-thimble trim` finds)
BUILD_ENV = "PI_THIMBLE_EMULATOR_BUILD"


def _built_geometry(g: PlatformGeometry) -> PlatformGeometry:
    env = os.environ.get(BUILD_ENV)
    if not env:
        return g
    try:
        d = json.loads(env)
        kw: dict[str, Any] = {k: tuple(d[k]) for k in ("center_us", "direction") if k in d}
        if set(d) - {"center_us", "direction"}:
            raise ValueError(f"unknown keys {sorted(set(d) - {'center_us', 'direction'})}")
        return dataclasses.replace(g, **kw)
    except (ValueError, TypeError) as exc:
        raise ConfigError(BUILD_ENV, env, f"JSON with center_us and/or direction ({exc})") \
            from exc
# --- end builder's tools ---


def _active(f: FaultSwitches) -> str:
    d = dataclasses.asdict(f)
    default = dataclasses.asdict(FaultSwitches())
    return ", ".join(f"{k}={v}" for k, v in d.items() if v != default[k])


def write_faults(path: str | os.PathLike[str], **switches: object) -> None:
    """Write a faults file atomically (for tests and operators): the whole set of switches."""
    f = parse_faults(switches)
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(dataclasses.asdict(f)), "utf-8")
    os.replace(tmp, p)
