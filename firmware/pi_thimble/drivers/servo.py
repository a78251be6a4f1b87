"""Servo output drivers: the PCA9685 (I2C PWM board), the Pololu Maestro (serial) and lgpio
software PWM on GPIOs.

Each driver sets three pulse widths per frame. The pulses arrive already limited by the caller
(``pi_thimble.limits``: that is the safety limit); a driver only refuses what its chip cannot
encode (NaN, ±inf, negative, beyond the chip's range), checking all three before sending any,
so a frame is applied whole or not at all. :meth:`ServoOutput.release` stops the pulses: hobby
servos then stop holding, which is the unpowered, no-force state of the thimble.
"""

from __future__ import annotations

import logging
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

from pi_thimble.buses import ByteStream, GpioPwm, I2cBus
from pi_thimble.drivers.base import (
    InvalidArgumentError,
    config_channels,
    config_float,
    config_int,
    contiguous_base,
    i2c_read_reg,
    i2c_write_reg,
)
from pi_thimble.errors import BusError, ConfigError, DriverError

log = logging.getLogger(__name__)


class ServoOutput(ABC):
    """Three servo channels driven with pulse widths [µs]."""

    chip: ClassVar[str]
    n_channels: ClassVar[int] = 3

    @property
    def resolution_us(self) -> float:
        """The step the chip encodes a pulse width in [µs]: a width is sent as the nearest
        multiple (0: any width)."""
        return 0.0

    @abstractmethod
    def set_pulses_us(self, pulses: Sequence[float]) -> None:
        """Send three pulse widths [µs] (one per channel, in the driver's channel order);
        0 stops that channel's pulses. InvalidArgumentError if one cannot be encoded (then nothing
        is sent); BusError if the bus fails."""

    @abstractmethod
    def release(self) -> None:
        """Stop the pulses on the three channels (the servos stop holding)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """A small JSON-able report for ``pi-thimble check`` (may talk to the chip)."""

    def check(self) -> None:  # noqa: B027 - optional hook
        """Ask the chip whether it is still there and configured; BusError / DriverError if not.
        Cheap enough to call about once a second from the device loop."""

    def close(self) -> None:
        """Release the servos (the bus stays open: its owner closes it). Idempotent."""
        self.release()

    def __enter__(self) -> ServoOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_frame(chip: str, pulses: Sequence[float], n: int, hi_us: float) -> None:
    """Refuse a frame that the chip cannot encode (before anything is sent)."""
    if len(pulses) != n:
        raise InvalidArgumentError(f"{chip} pulses", pulses, f"{n} pulse widths [µs]")
    for i in range(n):
        p = pulses[i]
        if not 0.0 <= p <= hi_us:  # False for NaN too
            raise InvalidArgumentError(f"{chip} pulses_us[{i}]", p,
                                  f"a finite width in [0, {hi_us:g}] µs (0 = off)")


# --------------------------------------------------------------------------- PCA9685

PCA9685_MODE1 = 0x00
PCA9685_MODE2 = 0x01
PCA9685_LED0 = 0x06  # LEDn_ON_L at 0x06 + 4n, then ON_H, OFF_L, OFF_H
PCA9685_ALL_LED = 0xFA
PCA9685_PRE_SCALE = 0xFE

MODE1_RESTART = 0x80
MODE1_EXTCLK = 0x40
MODE1_AI = 0x20
MODE1_SLEEP = 0x10
MODE1_ALLCALL = 0x01
MODE2_OUTDRV = 0x04
LED_FULL = 0x10  # bit 4 of LEDn_ON_H (full on) / LEDn_OFF_H (full off)

PCA9685_OSC_HZ = 25e6


def pca9685_prescale(freq_hz: float, osc_hz: float = PCA9685_OSC_HZ) -> int:
    """PRE_SCALE for an output frequency: round(osc / (4096 · f)) − 1 (121 for 50 Hz)."""
    return int(round(osc_hz / (4096.0 * freq_hz))) - 1


class PCA9685(ServoOutput):
    """NXP PCA9685: 16-channel, 12-bit PWM over I2C (0x40–0x7F), 25 MHz internal oscillator.

    Start-up on a chip that already runs at our PRE_SCALE (awake, AI set): only our
    channels are set full off; the oscillator and the other channels are left alone (another
    thimble on the same chip keeps its pulses), with a warning when other channels are driven
    and ``warn_shared`` (two services on one chip are unsupported). Otherwise the full
    start-up sequence: read MODE1 (probe); MODE1 = SLEEP | AI (the oscillator must be off to
    write PRE_SCALE); MODE2 = OUTDRV (totem pole; OCH = 0 so outputs change at the I2C STOP);
    PRE_SCALE; our channels full off; MODE1 = AI (wake); wait 500 µs for the oscillator;
    MODE1 = AI | RESTART (resumes a chip that was put to sleep with channels running); read
    back PRE_SCALE and MODE1.

    A frame is one auto-increment block write of the three channels' LEDn_ON/OFF registers
    when the channels are consecutive (all three update together at the STOP), else three
    4-byte writes. Pulses start at count 0 (LEDn_ON = 0) and end at
    OFF = round(pulse · osc / (prescale + 1)).
    """

    chip = "PCA9685"

    def __init__(self, i2c: I2cBus, address: int = 0x40, channels: Sequence[int] = (0, 1, 2),
                 freq_hz: float = 50.0, osc_hz: float = PCA9685_OSC_HZ,
                 warn_shared: bool = True, sibling_channels: Sequence[int] = ()) -> None:
        self._i2c = i2c
        #: warn when other channels are driven at start-up (off for the rig's own thimbles)
        self.warn_shared = warn_shared
        #: channels of the other thimbles of this same service (not "someone else")
        self.sibling_channels = tuple(sibling_channels)
        self.address = config_int("servo.address", address, 0x40, 0x7F)
        self.channels = config_channels("servo.channels", channels, 3, 0, 15)
        self.osc_hz = config_float("servo.osc_hz", osc_hz, 20e6, 30e6)
        freq = config_float("servo.freq_hz", freq_hz, 24.0, 1526.0)
        self.prescale = pca9685_prescale(freq, self.osc_hz)
        if not 3 <= self.prescale <= 255:
            raise ConfigError("servo.freq_hz", freq_hz,
                              f"a frequency giving PRE_SCALE 3..255 at {self.osc_hz:g} Hz")
        #: The frequency the chip actually produces [Hz] (prescale is an integer).
        self.freq_hz = self.osc_hz / (4096.0 * (self.prescale + 1))
        self._counts_per_us = self.osc_hz / (self.prescale + 1) * 1e-6
        self._max_us = 4095.0 / self._counts_per_us  # 12-bit OFF count
        base = contiguous_base(self.channels)
        self._base = base
        if base is not None:
            self._buf = bytearray(12)
            self._slots = tuple(4 * (ch - base) for ch in self.channels)
        else:
            self._bufs = tuple(bytearray(4) for _ in self.channels)
        self._init_chip()

    # -- bus access with context in the error

    def _write(self, reg: int, data: bytes | bytearray) -> None:
        i2c_write_reg(self._i2c, "PCA9685", self.address, reg, bytes(data))

    def _read(self, reg: int, n: int) -> bytes:
        return i2c_read_reg(self._i2c, "PCA9685", self.address, reg, n)

    # --- shared chip (one-Pi rig): start-up leaves a running chip alone -------------------
    def _running_ok(self) -> bool:
        """The chip already runs at our PRE_SCALE, awake, auto-increment on (another thimble
        of this service, a previous run of this service, or — unsupported — another
        process drives it): then start-up must not sleep it or touch other channels."""
        mode1, = self._read(PCA9685_MODE1, 1)  # probe: NAK -> BusError
        prescale, = self._read(PCA9685_PRE_SCALE, 1)
        return (prescale == self.prescale and not mode1 & (MODE1_SLEEP | MODE1_RESTART)
                and bool(mode1 & MODE1_AI))

    def foreign_channels(self) -> list[int]:
        """Channels other than ours whose outputs are not full off (someone else drives
        them)."""
        regs = self._read(PCA9685_LED0, 32) + self._read(PCA9685_LED0 + 32, 32)  # SMBus: ≤ 32
        out = []
        for ch in range(16):
            if ch in self.channels or ch in self.sibling_channels:
                continue
            on_h, off_h = regs[4 * ch + 1], regs[4 * ch + 3]
            if not off_h & LED_FULL or on_h & LED_FULL:
                out.append(ch)
        return out

    def _init_chip(self) -> None:
        if self._running_ok():
            self.release()  # our channels off; the oscillator and other channels untouched
            if self.warn_shared:
                others = self.foreign_channels()
                if others:
                    log.warning(
                        "PCA9685 at %#04x already runs with channels %s driven by someone "
                        "else: two services sharing one chip is unsupported (serve every "
                        "thimble of this Pi from one pi-thimble with [[thimbles]], "
                        "docs/deploy.md); start-up left the chip running", self.address, others)
            self.check()
            return
        self._full_init()

    def _full_init(self) -> None:
        # --- end shared chip (the probe was _running_ok's MODE1 read) -------------------------
        self._write(PCA9685_MODE1, bytes((MODE1_SLEEP | MODE1_AI,)))
        self._write(PCA9685_MODE2, bytes((MODE2_OUTDRV,)))
        self._write(PCA9685_PRE_SCALE, bytes((self.prescale,)))
        self.release()
        self._write(PCA9685_MODE1, bytes((MODE1_AI,)))
        time.sleep(600e-6)  # oscillator start-up: >= 500 µs before RESTART
        self._write(PCA9685_MODE1, bytes((MODE1_AI | MODE1_RESTART,)))
        self.check()

    def reinit(self) -> None:
        """Run the start-up sequence again (after a power glitch reset the chip)."""
        self._init_chip()

    # -- frames

    def counts_for_us(self, pulse_us: float) -> int:
        """The 12-bit OFF count that ends a pulse of ``pulse_us`` [µs] (pulse starts at 0)."""
        return int(round(pulse_us * self._counts_per_us))

    def _send(self, offs: Sequence[int]) -> None:
        """Write LEDn_ON = 0 and LEDn_OFF = off (``off`` < 0: full off) for our channels."""
        if self._base is not None:
            buf = self._buf
            for slot, off in zip(self._slots, offs, strict=True):
                buf[slot] = 0
                buf[slot + 1] = 0
                if off < 0:
                    buf[slot + 2] = 0
                    buf[slot + 3] = LED_FULL
                else:
                    buf[slot + 2] = off & 0xFF
                    buf[slot + 3] = off >> 8
            self._write(PCA9685_LED0 + 4 * self._base, buf)
            return
        for ch, b, off in zip(self.channels, self._bufs, offs, strict=True):
            b[0] = b[1] = 0
            b[2], b[3] = (0, LED_FULL) if off < 0 else (off & 0xFF, off >> 8)
            self._write(PCA9685_LED0 + 4 * ch, b)

    @property
    def resolution_us(self) -> float:
        """One count of the 12-bit PWM: 4.88 µs at 50 Hz."""
        return 1.0 / self._counts_per_us

    def set_pulses_us(self, pulses: Sequence[float]) -> None:
        _check_frame(self.chip, pulses, 3, self._max_us)
        k = self._counts_per_us
        # A pulse that rounds to 0 counts is sent as full off (ON == OFF would be no pulse too).
        offs = [(int(p * k + 0.5) or -1) for p in pulses]
        self._send(offs)

    def release(self) -> None:
        self._send((-1, -1, -1))

    def check(self) -> None:
        mode1, = self._read(PCA9685_MODE1, 1)
        prescale, = self._read(PCA9685_PRE_SCALE, 1)
        if prescale != self.prescale or mode1 & (MODE1_SLEEP | MODE1_RESTART) or not (
            mode1 & MODE1_AI
        ):
            raise DriverError(
                f"PCA9685 at {self.address:#04x}: MODE1 = {mode1:#04x}, PRE_SCALE = {prescale} "
                f"(want awake, AI set, PRE_SCALE {self.prescale}): the chip was reset or is "
                f"not a PCA9685; re-initialise")

    def describe(self) -> dict[str, Any]:
        mode1, = self._read(PCA9685_MODE1, 1)
        prescale, = self._read(PCA9685_PRE_SCALE, 1)
        return {"chip": self.chip, "bus": repr(self._i2c), "address": f"{self.address:#04x}",
                "channels": list(self.channels), "prescale": prescale,
                "freq_hz": round(self.freq_hz, 3), "resolution_us": self.resolution_us,
                "mode1": f"{mode1:#04x}"}


# --------------------------------------------------------------------------- Pololu Maestro

MAESTRO_SET_TARGET = 0x84
MAESTRO_GET_POSITION = 0x90
MAESTRO_GET_ERRORS = 0xA1
MAESTRO_MAX_QUARTER_US = 0x3FFF  # 14 bits in two 7-bit data bytes
MAESTRO_ERRORS = ("serial signal", "serial overrun", "serial RX buffer full", "serial CRC",
                  "serial protocol", "serial timeout", "script stack", "script call stack",
                  "script program counter")


MAESTRO_SERIAL_ERRORS = 0x003F  #: bits 0..5: after one of these the board goes home


def maestro_errors(bits: int) -> list[str]:
    """Names of the error bits a Maestro reports (get-errors answer)."""
    return [name for i, name in enumerate(MAESTRO_ERRORS) if bits >> i & 1]


class Maestro(ServoOutput):
    """Pololu Maestro (Micro 6 / Mini 12, 18, 24) over its serial command port, compact protocol.

    Set target: ``0x84, channel, target & 0x7F, (target >> 7) & 0x7F`` with the target in
    quarter-microseconds (1500 µs -> 6000); target 0 stops the channel's pulses. A frame is the
    three commands in one write. Get position ``0x90, channel`` answers two bytes (low, high);
    get errors ``0xA1`` answers two bytes of error bits and clears them.

    The Maestro clips targets to each channel's min/max set in its own settings (Maestro Control
    Center, factory 992–2000 µs): widen them there to the range the config allows.

    A serial line gives no error on a write that nobody hears, so the driver asks the board for
    its error bits on start-up, in :meth:`check`, and every ``check_every`` frames (0 = never);
    no answer within the stream's timeout is a BusError.
    """

    chip = "Maestro"

    @property
    def resolution_us(self) -> float:
        """Targets are quarter-microseconds."""
        return 0.25

    def __init__(self, stream: ByteStream, channels: Sequence[int] = (0, 1, 2),
                 check_every: int = 100) -> None:
        self._stream = stream
        self._name = str(getattr(stream, "port", None) or repr(stream))
        self.channels = config_channels("servo.channels", channels, 3, 0, 23)
        self.check_every = config_int("servo.check_every", check_every, 0, 1_000_000)
        self._buf = bytearray(12)
        for i, ch in enumerate(self.channels):
            self._buf[4 * i] = MAESTRO_SET_TARGET
            self._buf[4 * i + 1] = ch
        self._frames = 0
        self.last_errors = 0
        self.check()  # probe: no answer -> BusError; also clears errors latched before us

    def _write(self, data: bytes | bytearray) -> None:
        try:
            n = self._stream.write(bytes(data))  # a snapshot, as the PCA9685's _write
        except OSError as e:  # pyserial's SerialException is an OSError
            raise BusError(f"Maestro on {self._name}: serial write failed: {e}") from e
        if n is not None and n != len(data):
            raise BusError(f"Maestro on {self._name}: wrote {n} of {len(data)} bytes")

    def _query(self, cmd: bytes, what: str) -> bytes:
        reset = getattr(self._stream, "reset_input_buffer", None)
        try:
            if reset is not None:
                reset()  # drop a late answer to an earlier query
            self._write(cmd)
            rx = self._stream.read(2)
        except OSError as e:
            raise BusError(f"Maestro on {self._name}: {what} failed: {e}") from e
        if len(rx) != 2:
            raise BusError(f"Maestro on {self._name}: no answer to {what} "
                           f"({len(rx)} of 2 bytes before the timeout)")
        return rx

    def set_pulses_us(self, pulses: Sequence[float]) -> None:
        _check_frame(self.chip, pulses, 3, MAESTRO_MAX_QUARTER_US / 4.0)
        buf = self._buf
        for i in range(3):
            q = int(pulses[i] * 4.0 + 0.5)
            buf[4 * i + 2] = q & 0x7F
            buf[4 * i + 3] = (q >> 7) & 0x7F
        self._write(buf)
        self._frames += 1
        if self.check_every and self._frames % self.check_every == 0:
            self.check()

    def release(self) -> None:
        buf = self._buf
        for i in range(3):
            buf[4 * i + 2] = buf[4 * i + 3] = 0
        self._write(buf)

    def get_errors(self) -> int:
        """The Maestro's error bits (reading clears them); see :func:`maestro_errors`."""
        rx = self._query(bytes((MAESTRO_GET_ERRORS,)), "get errors")
        return rx[0] | rx[1] << 8

    def get_positions_us(self) -> tuple[float, ...]:
        """The three channels' current pulse widths [µs] as the board reports them (0 = off)."""
        out = []
        for ch in self.channels:
            rx = self._query(bytes((MAESTRO_GET_POSITION, ch)), f"get position of channel {ch}")
            out.append((rx[0] | rx[1] << 8) / 4.0)
        return tuple(out)

    def check(self) -> None:
        bits = self.get_errors()
        if bits:
            log.warning("Maestro reported errors %#06x: %s", bits, ", ".join(maestro_errors(bits)))
        self.last_errors = bits
        if bits & MAESTRO_SERIAL_ERRORS and self._frames:
            # after a serial error the board sends its servos to their home positions
            # (factory: off): the pose the device believes in is gone; FAULT, then the retry
            # writes the safe pose again (the read above cleared the bits)
            raise DriverError(f"Maestro on {self._name}: serial error "
                              f"({', '.join(maestro_errors(bits & MAESTRO_SERIAL_ERRORS))}): "
                              f"the board sent its servos home")

    def describe(self) -> dict[str, Any]:
        bits = self.get_errors()
        return {"chip": self.chip, "stream": self._name, "channels": list(self.channels),
                "resolution_us": self.resolution_us, "errors": maestro_errors(bits),
                "positions_us": list(self.get_positions_us())}


# --------------------------------------------------------------------------- lgpio

LGPIO_MIN_US = 500.0
LGPIO_MAX_US = 2500.0


class LgpioServo(ServoOutput):
    """Software servo pulses on three GPIOs (BCM numbers) through a :class:`GpioPwm` (lgpio).

    For a Pi without a servo board (the Pi 5 runs lgpio, not pigpio). lgpio takes whole
    microseconds in 500–2500 µs (and no longer than the period: at most 2222 µs at 450 Hz), or 0
    for off, at 40–500 Hz.
    """

    chip = "lgpio"

    @property
    def resolution_us(self) -> float:
        """lgpio takes whole microseconds."""
        return 1.0

    def __init__(self, pwm: GpioPwm, gpios: Sequence[int] = (12, 13, 18),
                 freq_hz: float = 50.0) -> None:
        self._pwm = pwm
        self.gpios = config_channels("servo.gpios", gpios, 3, 0, 53)
        self.freq_hz = config_float("servo.freq_hz", freq_hz, 40.0, 500.0)
        #: the longest pulse lgpio takes: 2500 µs, and no longer than the period at the
        #: (integer) frequency lgpio is given (e.g. 2222 µs at 450 Hz)
        self._max_us = float(min(LGPIO_MAX_US, math.floor(1e6 / round(self.freq_hz))))
        self.release()

    def _servo(self, gpio: int, pulse_us: float) -> None:
        try:
            self._pwm.servo(gpio, pulse_us, self.freq_hz)
        except OSError as e:
            raise BusError(f"lgpio servo on GPIO {gpio} ({self._pwm!r}) failed: {e}") from e

    def set_pulses_us(self, pulses: Sequence[float]) -> None:
        hi = self._max_us
        _check_frame(self.chip, pulses, 3, hi)
        for i in range(3):
            p = pulses[i]
            if 0.0 < p < LGPIO_MIN_US:
                raise InvalidArgumentError(f"lgpio pulses_us[{i}]", p,
                                      f"0 (off) or [{LGPIO_MIN_US:g}, {hi:g}] µs")
        for gpio, p in zip(self.gpios, pulses, strict=True):
            self._servo(gpio, float(round(p)))

    def release(self) -> None:
        for gpio in self.gpios:
            self._servo(gpio, 0.0)

    def describe(self) -> dict[str, Any]:
        return {"chip": self.chip, "pwm": repr(self._pwm), "gpios": list(self.gpios),
                "freq_hz": self.freq_hz, "resolution_us": self.resolution_us}


