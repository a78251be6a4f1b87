"""The emulated chips of a one-Pi rig: one ADC and one servo board shared by every thimble.

A multi-thimble service (``[[thimbles]]``, :mod:`pi_thimble.multi`) over the emulator sees the
Pi's topology: one emulated MCP3008 (or ADS1115) whose inputs are the thimbles' FSR dividers
(each thimble's physics on its own ``hardware.adc.channel``, 0 V on unused inputs), and one
emulated PCA9685 (or Maestro, or GPIO PWM) whose channels drive each thimble's servos. Each
thimble keeps its own :class:`pi_thimble.emulator.device.EmulatedThimble` (physics, fault
switches, status file) over these shared chips.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from pi_thimble.buses import ByteStream, open_serial
from pi_thimble.config import Config
from pi_thimble.emulator import chips
from pi_thimble.emulator.chips import close_chips
from pi_thimble.emulator.cpu import CpuMeter

log = logging.getLogger(__name__)


class SharedChips:
    """The chip emulators of one rig, built from the shared ``[hardware]`` of ``cfg``."""

    def __init__(self, cfg: Config, clock: Callable[[], float] = time.monotonic) -> None:
        a, s = cfg.hardware.adc, cfg.hardware.servos
        self.clock = clock
        self._analog: dict[int, Callable[[int], float]] = {}
        self.chips: list[object] = []
        self.spi: chips.EmulatedMCP3008 | None = None
        self.stream: ByteStream | None = None
        self.pwm: chips.EmulatedGpioPwm | None = None
        self.maestro: chips.MaestroPty | None = None
        self.pca: chips.EmulatedPCA9685 | None = None
        self.i2c = chips.EmulatedI2c()
        self.chips.append(self.i2c)
        self.adc_chip: chips.EmulatedMCP3008 | chips.EmulatedADS1115
        try:
            if a.chip == "mcp3008":
                self.adc_chip = chips.EmulatedMCP3008(vref=a.vref, analog=self.analog)
                self.spi = self.adc_chip
            else:
                self.adc_chip = chips.EmulatedADS1115(analog=self.analog, vdd=a.vref,
                                                      clock=clock)
                self.i2c.attach(a.i2c_address, self.adc_chip)
            self.chips.append(self.adc_chip)
            if s.driver == "pca9685":
                self.pca = chips.EmulatedPCA9685(clock=clock)
                self.i2c.attach(s.i2c_address, self.pca)
                self.chips.append(self.pca)
            elif s.driver == "maestro":
                self.maestro = chips.MaestroPty(n_channels=24)
                self.chips.append(self.maestro)
                self.stream = open_serial(self.maestro.path, s.baud)
            else:
                self.pwm = chips.EmulatedGpioPwm()
                self.chips.append(self.pwm)
        except BaseException:
            self.close()
            raise
        # what the emulated chips (and the physics they sample) cost this process: the
        # benchmarks subtract it (a Pi runs the real chips instead)
        self.meter = CpuMeter()
        if self.spi is not None:
            self.spi.xfer = self.meter.wrap(self.spi.xfer)  # type: ignore[method-assign]
        self.i2c.write = self.meter.wrap(self.i2c.write)  # type: ignore[method-assign]
        self.i2c.read = self.meter.wrap(self.i2c.read)  # type: ignore[method-assign]

    def register(self, channel: int, analog: Callable[[int], float]) -> None:
        """Wire one thimble's divider to ADC input ``channel``."""
        if channel in self._analog:
            raise ValueError(f"ADC input {channel} is already wired to another thimble")
        self._analog[channel] = analog

    def analog(self, channel: int) -> float:
        """The voltage on ADC input ``channel`` [V] (0 V where no thimble is wired)."""
        f = self._analog.get(channel)
        return 0.0 if f is None else f(channel)

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
            self.stream = None

        close_chips(self.chips)
        self.chips = []
