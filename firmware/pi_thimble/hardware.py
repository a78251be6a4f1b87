"""The hardware backend: an ADC channel and a three-servo output, built from the config.

The backends are a table of lazily imported openers (:data:`BACKENDS`), as python-can's
interfaces or gpiozero's pin factories are: ``backend = "pi"`` opens the real buses of
:mod:`pi_thimble.buses` (spidev, smbus2, pyserial, lgpio, each imported only by the bus that
needs it); ``backend = "emulated"`` builds the same chip drivers over the chip emulators and the
thimble physics of :mod:`pi_thimble.emulator` (pure Python and numpy, shipped in the Pi wheel,
so the emulated service runs on a laptop or on the Pi itself as a self-test). Either way the
device loop talks to the same :class:`Hardware` object and the same drivers: only chips and
physics are emulated.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pi_thimble import buses
from pi_thimble.buses import ByteStream, GpioPwm, I2cBus, SpiBus
from pi_thimble.config import AdcConfig, Config, ServoConfig
from pi_thimble.drivers.adc import ADS1115, MCP3008, Adc
from pi_thimble.drivers.servo import PCA9685, LgpioServo, Maestro, ServoOutput
from pi_thimble.errors import BusError, ConfigError, DriverError

if TYPE_CHECKING:
    from pi_thimble.emulator.device import EmulatedThimble

log = logging.getLogger(__name__)


def close_all(closers: Sequence[Callable[[], None]], *, quiet: bool = False) -> None:
    """Call every closer, last opened first; one that fails is logged (or, with ``quiet``,
    while another error is already on its way, ignored) and the rest still run."""
    for closer in reversed(closers):
        try:
            closer()
        except Exception as exc:  # noqa: BLE001 - closing must not stop halfway
            if not quiet:
                log.warning("closing hardware: %s", exc)


@dataclass
class Hardware:
    """One thimble's ADC channel and servo output, and what must be closed with them."""

    adc: Adc
    servos: ServoOutput
    channel: int  #: ADC input of the FSR divider
    oversample: int  #: ADC reads per loop period
    backend: str
    emulator: EmulatedThimble | None = None  #: the emulated thimble ("emulated" only)
    _closers: list[Callable[[], None]] = field(default_factory=list, repr=False)
    _closed: bool = field(default=False, repr=False)

    def read_volts(self, out: list[float]) -> int:
        """Append ``oversample`` divider voltages [V] to ``out``; return the last raw count.

        Raises BusError when the bus fails.
        """
        adc, ch = self.adc, self.channel
        scale = adc.full_scale_v / (adc.max_counts + 1)
        counts = 0
        for _ in range(self.oversample):
            counts = adc.read_counts(ch)
            out.append(counts * scale)
        return counts

    @property
    def pulse_step_us(self) -> float:
        """The step the servo chip sends pulse widths in [µs] (0: any width)."""
        return self.servos.resolution_us

    def write_pulses(self, pulses_us: Sequence[float]) -> None:
        """Send three (already limited) pulse widths [µs]; BusError when the bus fails."""
        self.servos.set_pulses_us(pulses_us)

    def check(self) -> None:
        """Ask the servo chip whether it is still there (BusError / DriverError if not)."""
        self.servos.check()

    def recover(self) -> None:
        """After a fault: ask the servo chip; if it was reset (DriverError), initialise it
        again. Raises BusError / DriverError while the hardware still fails."""
        try:
            self.servos.check()
        except DriverError:
            reinit = getattr(self.servos, "reinit", None)
            if reinit is None:
                raise
            log.warning("servo chip was reset: initialising it again")
            reinit()

    def poll(self, now: float) -> None:
        """Housekeeping at low rate: the emulator reads its fault switches; nothing on a Pi."""
        if self.emulator is not None:
            self.emulator.poll(now)

    def state_published(self, seq: int, t_device: float) -> None:
        """The device published the State ``seq`` at ``t_device`` [s]: the emulator writes its
        ground truth for it (its truth file); nothing on a Pi."""
        if self.emulator is not None:
            self.emulator.record_state(seq, t_device)

    def release(self) -> None:
        """Stop the servo pulses (servos unpowered: no force on the finger)."""
        try:
            self.servos.release()
        except BusError as exc:
            log.error("could not release the servos: %s", exc)

    def describe(self) -> dict[str, Any]:
        """A report of both chips (talks to them)."""
        return {"backend": self.backend, "adc": self.adc.describe(),
                "adc_channel": self.channel, "oversample": self.oversample,
                "servos": self.servos.describe()}

    def close(self) -> None:
        """Release the servos, then close chips and buses. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.release()
        close_all(self._closers)

    def __enter__(self) -> Hardware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_adc(a: AdcConfig, spi: SpiBus | None, i2c: I2cBus | None) -> Adc:
    if a.chip == "mcp3008":
        assert spi is not None, "an MCP3008 is opened over the SPI bus"
        return MCP3008(spi, vref=a.vref)
    assert i2c is not None, "an ADS1115 is opened over the I2C bus"
    # continuous conversions: an oversampled read is one register read, not a sleep per sample
    return ADS1115(i2c, address=a.i2c_address, pga_v=a.pga_v, data_rate=a.data_rate,
                   vref=a.vref, mode="continuous")


def _make_servos(s: ServoConfig, i2c: I2cBus | None, stream: ByteStream | None,
                 pwm: GpioPwm | None) -> ServoOutput:
    if s.driver == "pca9685":
        assert i2c is not None, "a PCA9685 is opened over the I2C bus"
        return PCA9685(i2c, address=s.i2c_address, channels=s.channels, freq_hz=s.freq_hz)
    if s.driver == "maestro":
        assert stream is not None, "a Maestro is opened over its serial port"
        return Maestro(stream, channels=s.channels)
    assert pwm is not None, "lgpio servos are driven over the GPIO chip"
    return LgpioServo(pwm, gpios=s.gpios, freq_hz=s.freq_hz)


@dataclass(frozen=True)
class Buses:
    """What the drivers are opened over: a Pi's buses, or the emulated chips' (None: not used
    by the config's ADC and servo driver)."""

    spi: SpiBus | None = None
    adc_i2c: I2cBus | None = None
    servo_i2c: I2cBus | None = None
    stream: ByteStream | None = None  # the Maestro's serial port
    pwm: GpioPwm | None = None  # the lgpio chip


def open_pi_buses(a: AdcConfig, s: ServoConfig, closers: list[Callable[[], None]]) -> Buses:
    """Open the real buses the ADC ``a`` and the servo driver ``s`` need: the SPI device, the
    I2C bus(es) (one per bus number, shared by both), the serial port or the GPIO chip; each
    one's close is appended to ``closers`` as it opens (so a failure half-way closes what
    opened)."""
    i2c_by_bus: dict[int, buses.SMBus2Bus] = {}

    def i2c(n: int) -> buses.SMBus2Bus:
        if n not in i2c_by_bus:
            bus = buses.SMBus2Bus(n)
            i2c_by_bus[n] = bus
            closers.append(bus.close)
        return i2c_by_bus[n]

    spi = None
    if a.chip == "mcp3008":
        spi = buses.SpidevBus(a.spi_bus, a.spi_device, a.spi_speed_hz)
        closers.append(spi.close)
    adc_i2c = i2c(a.i2c_bus) if a.chip == "ads1115" else None
    stream = pwm = None
    if s.driver == "maestro":
        stream = buses.open_serial(s.port, s.baud)
        closers.append(stream.close)
    elif s.driver == "lgpio":
        pwm = buses.LgpioPwm(s.gpio_chip)
        closers.append(pwm.close)
    servo_i2c = i2c(s.i2c_bus) if s.driver == "pca9685" else None
    return Buses(spi=spi, adc_i2c=adc_i2c, servo_i2c=servo_i2c, stream=stream, pwm=pwm)


def open_pi(cfg: Config, clock: Callable[[], float] = time.monotonic) -> Hardware:
    """Open the real buses and chips of a Raspberry Pi (``clock`` is unused: real chips keep
    their own time; it is there so that every backend opens alike)."""
    a, s = cfg.hardware.adc, cfg.hardware.servos
    closers: list[Callable[[], None]] = []
    try:
        b = open_pi_buses(a, s, closers)
        adc = make_adc(a, b.spi, b.adc_i2c)
        closers.append(adc.close)
        servos = _make_servos(s, b.servo_i2c, b.stream, b.pwm)
    except BaseException:
        close_all(closers, quiet=True)  # already failing: keep the first error
        raise
    return Hardware(adc=adc, servos=servos, channel=a.channel, oversample=a.oversample,
                    backend="pi", _closers=closers)


def open_emulated(cfg: Config, clock: Callable[[], float] = time.monotonic) -> Hardware:
    """The real drivers over the chip emulators and the thimble physics."""
    # the emulator (chip emulators, numpy physics), for the emulated backend only, is
    # deferred: a Pi's service never imports it
    from pi_thimble.emulator.device import EmulatedThimble

    emu = EmulatedThimble(cfg, seed=cfg.hardware.emulator.seed,
                          faults=cfg.hardware.emulator.faults, clock=clock)
    a, s = cfg.hardware.adc, cfg.hardware.servos
    try:
        adc = make_adc(a, emu.spi, emu.i2c)
        servos = _make_servos(s, emu.i2c, emu.stream, emu.pwm)
    except BaseException:
        emu.close()
        raise
    return Hardware(adc=adc, servos=servos, channel=a.channel, oversample=a.oversample,
                    backend="emulated", emulator=emu, _closers=[emu.close, adc.close])


#: ``hardware.backend`` → (module, opener); the module is imported only when the backend is used.
BACKENDS: dict[str, tuple[str, str]] = {
    "pi": ("pi_thimble.hardware", "open_pi"),
    "emulated": ("pi_thimble.hardware", "open_emulated"),
}


def open_hardware(cfg: Config, clock: Callable[[], float] = time.monotonic) -> Hardware:
    """Build the backend the config names."""
    try:
        module, name = BACKENDS[cfg.hardware.backend]
    except KeyError:
        raise ConfigError("hardware.backend", cfg.hardware.backend,
                          " or ".join(repr(b) for b in BACKENDS)) from None
    opener: Callable[..., Hardware] = getattr(importlib.import_module(module), name)
    return opener(cfg, clock)
