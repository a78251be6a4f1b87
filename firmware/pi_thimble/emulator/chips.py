"""Chip emulators that answer the real byte protocols over the firmware's bus interfaces.

The firmware's drivers (``pi_thimble.drivers``) run unchanged against these: an MCP3008 decoded
from the SPI bit stream, an I2C bus with an ADS1115 and a PCA9685 at their addresses, a Pololu
Maestro behind a real pseudo-terminal (pyserial opens ``MaestroPty.path``), and an lgpio-like
GPIO PWM. The analogue inputs are callables (the physics in ``pi_thimble.emulator.physics``
provides them); the servo outputs are read back as pulse widths [µs] derived from what the
chips were told (``pulses_us(channel)``, ``None`` when a channel sends no pulses).

Fault switches, on every chip: ``bus_error = True`` makes each transfer fail as the kernel
driver would (OSError ``EIO`` on SPI / GPIO, ``EREMOTEIO`` = NAK on I2C; the Maestro goes
silent, as with a cut wire). ``EmulatedMCP3008.unplugged`` lets MISO float high,
``EmulatedADS1115.stall`` never finishes a conversion, ``EmulatedPCA9685.power_cycle()`` resets
its registers as a supply glitch would.

Time stamps for benchmarks (``pi_thimble.latency``), on the monotonic clock [s], set at the end of
the transfer that did it: ``EmulatedMCP3008.t_conversion`` (last conversion), and for the servo
chips the last write that set pulse widths, with the writing thread's ident
(``EmulatedPCA9685.t_pulse_write`` / ``pulse_write_thread`` / ``pulse_write_changed``, the
Maestro's ``t_target`` on its pty thread, ``EmulatedGpioPwm.t_servo`` / ``servo_thread``).
They only record; nothing in the byte protocols depends on them.

Where a datasheet leaves a case undefined, the emulator picks the answer that makes a driver
bug visible and says so in the docstring (NAK on a reserved register, 0xFF for extra bytes).
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Iterable
from typing import Protocol

log = logging.getLogger(__name__)

Analog = Callable[[int], float]
Clock = Callable[[], float]


def close_chips(chips: Iterable[object]) -> None:
    """Close every emulated chip that has a ``close`` (one that fails is logged, the others
    are still closed)."""
    for chip in chips:
        close = getattr(chip, "close", None)
        if close is not None:
            try:
                close()
            except Exception as exc:  # noqa: BLE001 - logged; keep closing the others
                log.warning("closing %r: %s", chip, exc)


def _zero(_channel: int) -> float:
    return 0.0


def _nak(what: str) -> OSError:
    return OSError(errno.EREMOTEIO, f"Remote I/O error (emulated NAK: {what})")


def _volts(analog: Analog, channel: int, chip: str) -> float:
    v = float(analog(channel))
    if not math.isfinite(v):
        raise ValueError(f"{chip} analog source returned {v!r} V for input {channel}: "
                         f"a voltage must be finite")
    return v


# --------------------------------------------------------------------------- MCP3008


class EmulatedMCP3008:
    """MCP3008 10-bit SPI ADC answering the bit stream of each transfer (an :class:`SpiBus`).

    Each :meth:`xfer` is one chip-select period. The first 1 bit clocked in is the start bit,
    the next four are SGL/DIFF and D2..D0; the chip samples on the next clock, drives the null
    bit (0) on the one after, then B9..B0 MSB first, then (if clocks continue) B1..B9 LSB first,
    then zeros. Where the chip does not drive MISO it floats high (reads 1): a driver that does
    not mask the undefined bits sees them.

    Args:
        vref: reference voltage [V]; code = floor(1024 · V_in / vref), clipped to 0..1023.
        analog: input voltage [V] of channel 0..7 (called once per conversion).
    """

    def __init__(self, vref: float = 3.3, analog: Analog = _zero) -> None:
        if not (math.isfinite(vref) and vref > 0):
            raise ValueError(f"vref = {vref!r}: must be a finite voltage > 0")
        self.vref = float(vref)
        self.analog = analog
        self.bus_error = False
        self.unplugged = False
        self.transfers = 0
        self.conversions = 0
        #: monotonic time [s] at the end of the last conversion (benchmarks); -inf: none yet
        self.t_conversion = -math.inf

    def code(self, sgl: bool, sel: int) -> int:
        """The 10-bit result for SGL/DIFF = ``sgl`` and D2..D0 = ``sel``."""
        if sgl:
            v = _volts(self.analog, sel, "MCP3008")
        else:  # pseudo-differential pairs: sel 2k -> CH2k - CH2k+1, 2k+1 -> the reverse
            p, n = (sel, sel + 1) if sel % 2 == 0 else (sel, sel - 1)
            v = _volts(self.analog, p, "MCP3008") - _volts(self.analog, n, "MCP3008")
        return min(max(math.floor(1024.0 * v / self.vref), 0), 1023)

    def xfer(self, data: bytes) -> bytes:
        if self.bus_error:
            raise OSError(errno.EIO, "Input/output error (emulated SPI failure)")
        self.transfers += 1
        nbits = 8 * len(data)
        ones = (1 << nbits) - 1
        word = int.from_bytes(data, "big")
        if self.unplugged or word == 0:
            return ones.to_bytes(len(data), "big")
        s = nbits - word.bit_length()  # index (from the first clock) of the start bit
        if s + 4 >= nbits:  # configuration incomplete: the chip never drives MISO
            return ones.to_bytes(len(data), "big")
        cfg = (word >> (nbits - 1 - (s + 4))) & 0xF
        code = self.code(bool(cfg & 0x8), cfg & 0x7)
        self.conversions += 1
        self.t_conversion = time.monotonic()
        lsb_first = 0
        for k in range(1, 10):
            lsb_first = (lsb_first << 1) | ((code >> k) & 1)
        stream = (code << 9) | lsb_first  # 20 bits: null bit (0), B9..B0, B1..B9; then zeros
        driven = nbits - (s + 6)  # clocks from the null bit on
        if driven <= 0:
            return ones.to_bytes(len(data), "big")
        tail = stream << (driven - 20) if driven >= 20 else stream >> (20 - driven)
        out = ((ones >> driven) << driven) | tail
        return out.to_bytes(len(data), "big")

    def close(self) -> None:
        """Nothing to release (the SpiBus contract)."""


# --------------------------------------------------------------------------- I2C bus


class I2cChip(Protocol):
    """What :class:`EmulatedI2c` needs from a chip attached to it."""

    bus_error: bool

    def i2c_write(self, reg: int, data: bytes) -> None: ...

    def i2c_read(self, reg: int, n: int) -> bytes: ...


class EmulatedI2c:
    """An I2C bus (an :class:`I2cBus`) with emulated chips attached at 7-bit addresses.

    A transfer to an empty address, or to a chip whose ``bus_error`` is set, is NAKed: OSError
    ``EREMOTEIO``, what smbus2 raises. ``bus_error`` on the bus itself (SDA held low) fails
    every transfer with ``EIO``. Blocks over 32 bytes raise ValueError, as smbus2 does.
    """

    def __init__(self) -> None:
        self._chips: dict[int, I2cChip] = {}
        self.bus_error = False
        self.closed = False
        self.transfers = 0

    def attach(self, addr: int, chip: I2cChip) -> I2cChip:
        """Put ``chip`` on the bus at ``addr`` (0x03..0x77); returns the chip."""
        if not 0x03 <= addr <= 0x77:
            raise ValueError(f"I2C address {addr!r}: 7-bit addresses 0x03..0x77 only")
        if addr in self._chips:
            raise ValueError(f"I2C address {addr:#04x} is already taken")
        self._chips[addr] = chip
        return chip

    def detach(self, addr: int) -> None:
        """Take the chip at ``addr`` off the bus (it then NAKs, as if unplugged)."""
        self._chips.pop(addr, None)

    def _chip(self, addr: int, reg: int, n: int) -> I2cChip:
        if self.closed:
            raise OSError(errno.EBADF, "emulated I2C bus is closed")
        if not 0 <= reg <= 0xFF:
            raise ValueError(f"I2C register {reg!r}: one byte, 0..255")
        if n > 32:
            raise ValueError(f"I2C block of {n} bytes: at most 32 (SMBus block limit)")
        if self.bus_error:
            raise OSError(errno.EIO, "Input/output error (emulated I2C bus fault)")
        chip = self._chips.get(addr)
        if chip is None:
            raise _nak(f"no device at {addr:#04x}")
        if chip.bus_error:
            raise _nak(f"device at {addr:#04x} faulted")
        self.transfers += 1
        return chip

    def write(self, addr: int, reg: int, data: bytes) -> None:
        self._chip(addr, reg, len(data)).i2c_write(reg, bytes(data))

    def read(self, addr: int, reg: int, n: int) -> bytes:
        if n < 1:
            raise ValueError(f"I2C read of {n} bytes: at least 1")
        return self._chip(addr, reg, n).i2c_read(reg, n)

    def close(self) -> None:
        self.closed = True

    def __repr__(self) -> str:
        chips = ", ".join(f"{a:#04x}: {type(c).__name__}" for a, c in sorted(self._chips.items()))
        return f"EmulatedI2c({{{chips}}})"


# --------------------------------------------------------------------------- ADS1115

_ADS_FS = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)  # PGA code -> FS [V]
_ADS_DR = (8, 16, 32, 64, 128, 250, 475, 860)  # DR code -> samples/s
_ADS_MUX = ((0, 1), (0, 3), (1, 3), (2, 3), (0, None), (1, None), (2, None), (3, None))


class EmulatedADS1115:
    """ADS1115 16-bit I2C ADC: pointer, conversion (0x00), config (0x01), thresholds (0x02/3).

    Registers are 16 bits, big-endian. The config register decodes OS, MUX, PGA, MODE and DR
    (comparator bits are stored, the ALERT/RDY pin is not emulated). In single-shot mode
    (MODE = 1) writing OS = 1 starts one conversion that takes 1 / DR; until it is done the OS
    bit reads 0, after it 1. In continuous mode (MODE = 0) a new conversion finishes every
    1 / DR after the config write; a config write while converting continuously (a MUX change)
    lets the conversion in progress finish with the old settings, so the first result of the
    new channel comes one to two periods after the write; OS reads 0 then (the datasheet
    leaves it open; the driver does not rely on it). A conversion reads the analog inputs when it
    finishes (lazily: at the first register access after it), each clamped to the ESD range
    [GND − 0.3, VDD + 0.3], and codes round(V_diff / FS · 32768) clipped to −32768..32767.

    Undefined cases: a pointer above 3 and a register write of other than 2 bytes are NAKed;
    reading more than 2 bytes pads with 0xFF.

    Args:
        analog: voltage [V] at input AIN0..AIN3.
        vdd: supply [V].
        clock: monotonic clock [s] (injectable for tests).
        rate_factor: actual / nominal data rate (0.9: 10 % slow, within the datasheet's spread).
    """

    RESET_CONFIG = 0x8583

    def __init__(self, analog: Analog = _zero, vdd: float = 3.3, clock: Clock = time.monotonic,
                 rate_factor: float = 1.0) -> None:
        self.analog = analog
        self.vdd = float(vdd)
        self.clock = clock
        self.rate_factor = float(rate_factor)
        self.bus_error = False
        self.stall = False
        self.conversions = 0
        self._lock = threading.Lock()
        self._config = self.RESET_CONFIG & 0x7FFF
        self._conv = 0
        self._lo, self._hi = 0x8000, 0x7FFF
        self._busy_until: float | None = None
        self._busy_cfg = 0
        self._cont_since: float | None = None
        self._cont_done = 0
        #: continuous mode, settings changed mid-conversion: it ends at _pending_until with
        #: the old config _pending_cfg
        self._pending_until: float | None = None
        self._pending_cfg = 0

    def _period(self, cfg: int) -> float:
        return 1.0 / (_ADS_DR[(cfg >> 5) & 7] * self.rate_factor)

    def _sample(self, cfg: int) -> int:
        p, n = _ADS_MUX[(cfg >> 12) & 7]
        lo, hi = -0.3, self.vdd + 0.3
        v = min(max(_volts(self.analog, p, "ADS1115"), lo), hi)
        if n is not None:
            v -= min(max(_volts(self.analog, n, "ADS1115"), lo), hi)
        code = math.floor(v / _ADS_FS[(cfg >> 9) & 7] * 32768.0 + 0.5)
        self.conversions += 1
        return min(max(code, -32768), 32767)

    def _settle(self, now: float) -> None:
        if self.stall:
            return
        if self._busy_until is not None and now >= self._busy_until:
            self._conv = self._sample(self._busy_cfg)
            self._busy_until = None
        if self._pending_until is not None and now >= self._pending_until:
            self._conv = self._sample(self._pending_cfg)  # finished on the old channel
            self._pending_until = None
        if self._cont_since is not None and now >= self._cont_since:
            k = int((now - self._cont_since) / self._period(self._config))
            if k > self._cont_done:
                self._conv = self._sample(self._config)
                self._cont_done = k

    def _status(self) -> int:
        idle = self._busy_until is None and self._cont_since is None
        return self._config | (0x8000 if idle else 0)

    def i2c_write(self, reg: int, data: bytes) -> None:
        if reg > 3:
            raise _nak(f"ADS1115 pointer {reg:#04x}: bits 7:2 must be 0")
        if not data:
            return  # pointer-only write
        if len(data) != 2:
            raise _nak(f"ADS1115 register write of {len(data)} bytes: registers are 16-bit")
        word = (data[0] << 8) | data[1]
        with self._lock:
            now = self.clock()
            self._settle(now)
            if reg == 1:
                old_cfg = self._config
                self._config = word & 0x7FFF
                if word & 0x0100:  # single-shot / power-down
                    self._cont_since = None
                    self._pending_until = None
                    if word & 0x8000 and self._busy_until is None:
                        self._busy_cfg = word
                        self._busy_until = now + self._period(word)
                elif self._cont_since is not None and now < self._cont_since:
                    pass  # still finishing the conversion of an earlier change: same rule
                elif self._cont_since is not None:
                    # continuous already: the conversion in progress finishes with the old
                    # settings; the new ones take effect from the next conversion
                    p_old = self._period(old_cfg)
                    k = int((now - self._cont_since) / p_old)
                    self._pending_cfg = old_cfg
                    self._pending_until = self._cont_since + (k + 1) * p_old
                    self._cont_since = self._pending_until
                    self._cont_done = 0
                else:  # continuous from power-down: conversions from now on, every 1 / DR
                    self._busy_until = None
                    self._cont_since = now
                    self._cont_done = 0
            elif reg == 2:
                self._lo = word
            elif reg == 3:
                self._hi = word
            # reg 0 (conversion) is read-only: the write is acknowledged and ignored

    def i2c_read(self, reg: int, n: int) -> bytes:
        if reg > 3:
            raise _nak(f"ADS1115 pointer {reg:#04x}: bits 7:2 must be 0")
        with self._lock:
            self._settle(self.clock())
            value = (self._conv & 0xFFFF, self._status(), self._lo, self._hi)[reg]
        raw = value.to_bytes(2, "big")
        return raw[:n] if n <= 2 else raw + b"\xff" * (n - 2)

    @property
    def config(self) -> int:
        """The config register as it reads now (OS bit = idle)."""
        with self._lock:
            self._settle(self.clock())
            return self._status()


# --------------------------------------------------------------------------- PCA9685

_MODE1, _MODE2, _LED0, _ALL_LED, _PRE_SCALE, _TESTMODE = 0x00, 0x01, 0x06, 0xFA, 0xFE, 0xFF
_RESTART, _EXTCLK, _AI, _SLEEP = 0x80, 0x40, 0x20, 0x10
_INVRT = 0x10
_FULL = 0x10


class EmulatedPCA9685:
    """PCA9685 16-channel 12-bit PWM controller with the datasheet's register behaviour.

    - MODE1 resets to 0x11 (SLEEP, ALLCALL). Going to sleep with a channel running sets RESTART
      and halts the outputs; writing RESTART = 1 (at least 500 µs after clearing SLEEP), or
      writing any PWM register, clears it and resumes them. EXTCLK is sticky.
    - PRE_SCALE (0xFE) is written only while SLEEP is set (a write while awake is ignored and
      recorded in :attr:`violations`); values below 3 read back as 3. Reset value 30 (200 Hz).
    - LEDn_ON_L/H, LEDn_OFF_L/H at 0x06 + 4n: 12-bit counts, bit 4 of the _H bytes is full
      on / full off (full off wins). Reset: every channel full off.
    - ALL_LED (0xFA..0xFD) writes every channel and reads back zero.
    - With MODE1.AI set, the register pointer increments after each byte: past 0x45 to 0x00,
      and from 0xFA through 0xFE, then to 0x00. Reserved registers (0x46..0xF9) are NAKed.
    - Outputs change at the end of a write (OCH = 0: at the STOP), so a block write is atomic.

    Args:
        osc_hz: internal oscillator [Hz] (a part's real one is off by a few percent).
        clock: monotonic clock [s], for the 500 µs oscillator start-up rule.
    """

    def __init__(self, osc_hz: float = 25e6, clock: Clock = time.monotonic) -> None:
        self.osc_hz = float(osc_hz)
        self.clock = clock
        self.bus_error = False
        self._lock = threading.Lock()
        #: Datasheet rules a driver broke (messages); a correct driver leaves it empty.
        self.violations: list[str] = []
        self.writes = 0
        #: the last write that touched a PWM (LEDn / ALL_LED) register, for benchmarks: its
        #: end [s, ``clock``], the ident of the thread that wrote, and whether any register
        #: value changed; ``pulse_writes`` counts such writes
        self.t_pulse_write = -math.inf
        self.pulse_write_thread = 0
        self.pulse_write_changed = False
        self.pulse_writes = 0
        self.power_cycle()
        self.violations.clear()

    def power_cycle(self) -> None:
        """Reset every register to its power-on value (a supply glitch)."""
        with self._lock:
            r = bytearray(256)
            r[_MODE1], r[_MODE2] = 0x11, 0x04
            r[0x02], r[0x03], r[0x04], r[0x05] = 0xE2, 0xE4, 0xE8, 0xE0
            for ch in range(16):
                r[_LED0 + 4 * ch + 3] = _FULL
            r[_PRE_SCALE] = 0x1E
            self._regs = r
            self._restart = False
            self._halted = False
            self._wake_t = -math.inf

    @staticmethod
    def _next(p: int) -> int:
        return 0 if p in (0x45, 0xFE, 0xFF) else p + 1

    def _active(self) -> bool:
        r = self._regs
        for ch in range(16):
            i = _LED0 + 4 * ch
            if not r[i + 3] & _FULL and (r[i + 1] & _FULL or r[i] != r[i + 2]
                                         or (r[i + 1] ^ r[i + 3]) & 0x0F):
                return True
        return False

    def _write_reg(self, p: int, b: int) -> None:
        r = self._regs
        if p == _MODE1:
            old = r[_MODE1]
            if b & _EXTCLK and not old & _EXTCLK:
                self.violations.append("MODE1.EXTCLK set: an external clock is not emulated")
            if not old & _SLEEP and b & _SLEEP:  # going to sleep
                if not self._halted and self._active():
                    self._restart = True
                self._halted = True
            elif old & _SLEEP and not b & _SLEEP:  # waking: oscillator starts
                self._wake_t = self.clock()
                if not self._restart:
                    self._halted = False
            if b & _RESTART and self._restart and not b & _SLEEP:
                if self.clock() - self._wake_t < 500e-6:
                    self.violations.append("MODE1.RESTART written less than 500 µs after wake")
                self._restart = False
                self._halted = False
            r[_MODE1] = (b & 0x7F) | (old & _EXTCLK) | (_RESTART if self._restart else 0)
        elif p == _PRE_SCALE:
            if r[_MODE1] & _SLEEP:
                r[_PRE_SCALE] = max(b, 3)
            else:
                self.violations.append(f"PRE_SCALE write of {b} ignored: SLEEP is not set")
        elif _LED0 <= p <= 0x45:
            r[p] = b & 0x1F if (p - _LED0) % 2 else b  # _H bytes: bits 7:5 reserved
            self._clear_restart()
        elif _ALL_LED <= p <= 0xFD:
            k = p - _ALL_LED
            v = b & 0x1F if k % 2 else b
            for ch in range(16):
                r[_LED0 + 4 * ch + k] = v
            self._clear_restart()
        elif p == _TESTMODE:
            self.violations.append(f"TestMode register written ({b:#04x}): reserved")
        else:  # MODE2, subaddresses, ALLCALLADR
            r[p] = b

    def _clear_restart(self) -> None:
        # A PWM register write (OCH = 0: at the STOP) clears RESTART and resumes the outputs.
        self._restart = False
        r0 = self._regs[_MODE1]
        self._regs[_MODE1] = r0 & ~_RESTART
        if not r0 & _SLEEP:
            self._halted = False

    def i2c_write(self, reg: int, data: bytes) -> None:
        if 0x46 <= reg <= 0xF9:
            raise _nak(f"PCA9685 register {reg:#04x} is reserved")
        with self._lock:
            self.writes += 1
            pwm = _LED0 <= reg <= 0x45 or _ALL_LED <= reg <= 0xFD
            before = bytes(self._regs[_LED0:0x46]) if pwm else b""
            p = reg
            for b in data:
                self._write_reg(p, b)
                if self._regs[_MODE1] & _AI:
                    p = self._next(p)
            if pwm:
                self.pulse_write_changed = before != self._regs[_LED0:0x46]
                self.pulse_writes += 1
                self.pulse_write_thread = threading.get_ident()
                self.t_pulse_write = self.clock()

    def i2c_read(self, reg: int, n: int) -> bytes:
        if 0x46 <= reg <= 0xF9:
            raise _nak(f"PCA9685 register {reg:#04x} is reserved")
        out = bytearray(n)
        with self._lock:
            p = reg
            for i in range(n):
                out[i] = 0 if _ALL_LED <= p <= 0xFD else self._regs[p]
                if self._regs[_MODE1] & _AI:
                    p = self._next(p)
        return bytes(out)

    # -- what the servos see

    @property
    def prescale(self) -> int:
        return self._regs[_PRE_SCALE]

    @property
    def frequency_hz(self) -> float:
        """PWM frame rate [Hz] = osc / (4096 · (prescale + 1))."""
        return self.osc_hz / (4096.0 * (self._regs[_PRE_SCALE] + 1))

    def counts(self, channel: int) -> tuple[int, int, bool, bool]:
        """(ON count, OFF count, full on, full off) of ``channel``."""
        if not 0 <= channel <= 15:
            raise ValueError(f"PCA9685 channel {channel!r}: 0..15")
        with self._lock:
            on_l, on_h, off_l, off_h = self._regs[_LED0 + 4 * channel:_LED0 + 4 * channel + 4]
        return ((on_h & 0x0F) << 8 | on_l, (off_h & 0x0F) << 8 | off_l,
                bool(on_h & _FULL), bool(off_h & _FULL))

    def pulses_us(self, channel: int) -> float | None:
        """Width [µs] of the pulses on ``channel``, or None when it sends none (asleep,
        halted, full off, full on, or ON == OFF)."""
        on, off, full_on, full_off = self.counts(channel)
        with self._lock:
            if self._regs[_MODE1] & _SLEEP or self._halted or full_off or full_on:
                return None
            width = (off - on) % 4096
            if width == 0:
                return None
            if self._regs[_MODE2] & _INVRT:
                width = 4096 - width
            return width * (self._regs[_PRE_SCALE] + 1) / self.osc_hz * 1e6


# --------------------------------------------------------------------------- Pololu Maestro

_MAESTRO_ARGS = {0x84: 3, 0x87: 3, 0x89: 3, 0x90: 1, 0x93: 0, 0xA1: 0, 0xA2: 0}
_POLOLU = 0xAA
_ERR_PROTOCOL = 1 << 4


class MaestroPty:
    """A Pololu Micro Maestro behind a real pseudo-terminal: pyserial opens :attr:`path`.

    A thread reads the master side and decodes the compact protocol (and the Pololu protocol,
    ``0xAA, device, command & 0x7F, ...``): set target ``0x84`` (quarter-µs, 0 = off; non-zero
    targets clipped to the channel's min/max as the board does), set speed ``0x87`` and
    acceleration ``0x89`` (stored; positions follow targets at once), get position ``0x90``
    (two bytes, low first), get moving state ``0x93``, get errors ``0xA1`` (two bytes, then
    cleared) and go home ``0xA2`` (all off). An unknown command, a data byte without a command,
    a command cut short by a new command byte, or a channel out of range sets the serial
    protocol error bit (0x0010) and is dropped, and every channel goes to its home position
    (``home_q``; factory: off), as the board does after a serial error.

    ``bus_error = True``: the board goes silent (bytes are dropped, nothing is answered), as
    with a cut wire or a browned-out board.

    Args:
        n_channels: 6 (Micro Maestro) up to 24.
        min_us, max_us: every channel's configured range [µs] (factory 992–2000 µs; wide by
            default here so that the firmware's own limits are what the servos see).
        device_number: the Pololu-protocol device number (factory 12).
    """

    def __init__(self, n_channels: int = 6, min_us: float = 500.0, max_us: float = 2500.0,
                 device_number: int = 12) -> None:
        if not 1 <= n_channels <= 24:
            raise ValueError(f"n_channels = {n_channels!r}: 1..24")
        self.n_channels = n_channels
        self.min_q = int(round(min_us * 4))
        self.max_q = int(round(max_us * 4))
        self.device_number = device_number
        self.bus_error = False
        self.commands = 0
        self.dropped = 0
        #: monotonic time [s] of the last decoded set-target command (on the pty thread)
        self.t_target = -math.inf
        self._lock = threading.Lock()
        self._targets = [0] * n_channels
        #: each channel's home position [quarter-µs] (0: off, the factory setting)
        self.home_q = [0] * n_channels
        self._speed = [0] * n_channels
        self._accel = [0] * n_channels
        self._errors = 0
        self._cmd: int | None = None
        self._need = 0
        self._args = bytearray()
        self._addressed = True
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="MaestroPty", daemon=True)
        self._thread.start()

    # -- the board

    def _protocol_error(self) -> None:
        self._errors |= _ERR_PROTOCOL
        self._cmd = None
        self._args.clear()
        self._go_home()

    def _go_home(self) -> None:
        """A serial error: every channel goes to its home position (:attr:`home_q`; factory:
        off, no pulses), as the board does; later commands are obeyed again."""
        self._targets = list(self.home_q)

    def _begin(self, b: int) -> None:
        self._args.clear()
        if b == _POLOLU:
            self._cmd, self._need = _POLOLU, 2
        elif b in _MAESTRO_ARGS:
            self._cmd, self._need, self._addressed = b, _MAESTRO_ARGS[b], True
        else:
            self._protocol_error()

    def _feed(self, b: int, out: bytearray) -> None:
        if b & 0x80:
            if self._cmd is not None:  # the previous command was cut short
                self._errors |= _ERR_PROTOCOL
                self._go_home()
            self._begin(b)
        elif self._cmd is None:
            self._errors |= _ERR_PROTOCOL
            self._go_home()
            return
        else:
            self._args.append(b)
        if self._cmd == _POLOLU:
            if len(self._args) < 2:
                return
            dev, cmd = self._args[0], self._args[1] | 0x80
            if cmd not in _MAESTRO_ARGS:
                self._protocol_error()
                return
            self._cmd, self._need, self._addressed = cmd, _MAESTRO_ARGS[cmd], (
                dev == self.device_number)
            self._args.clear()
        if self._cmd is not None and len(self._args) == self._need:
            cmd, args = self._cmd, bytes(self._args)
            self._cmd = None
            self._args.clear()
            if self._addressed:
                self._execute(cmd, args, out)

    def _execute(self, cmd: int, a: bytes, out: bytearray) -> None:
        if cmd in (0x84, 0x87, 0x89, 0x90) and a[0] >= self.n_channels:
            self._errors |= _ERR_PROTOCOL
            self._go_home()
            return
        if cmd == 0x84:
            q = a[1] | a[2] << 7
            self._targets[a[0]] = 0 if q == 0 else min(max(q, self.min_q), self.max_q)
            self.commands += 1
            self.t_target = time.monotonic()
        elif cmd == 0x87:
            self._speed[a[0]] = a[1] | a[2] << 7
        elif cmd == 0x89:
            self._accel[a[0]] = a[1] | a[2] << 7
        elif cmd == 0x90:
            q = self._targets[a[0]]
            out += bytes((q & 0xFF, q >> 8))
        elif cmd == 0x93:
            out.append(0)
        elif cmd == 0xA1:
            out += bytes((self._errors & 0xFF, self._errors >> 8))
            self._errors = 0
        elif cmd == 0xA2:
            self._targets = list(self.home_q)

    def feed(self, data: bytes) -> bytes:
        """Decode ``data`` as if it came over the serial line; returns the board's answer
        (what the thread writes back). For tests that want the decoder without the pty."""
        out = bytearray()
        with self._lock:
            for b in data:
                self._feed(b, out)
        return bytes(out)

    def _run(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 1.0)
            except (OSError, ValueError):
                return
            if self._wake_r in ready or self._closed:
                return
            if self._master not in ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                time.sleep(0.01)
                continue
            if self.bus_error:
                self.dropped += len(data)
                continue
            answer = self.feed(data)
            if answer:
                try:
                    os.write(self._master, answer)
                except OSError:
                    pass

    # -- what the servos see

    def targets_us(self, channel: int) -> float | None:
        """Target pulse width [µs] of ``channel``, or None when it is off (target 0)."""
        if not 0 <= channel < self.n_channels:
            raise ValueError(f"Maestro channel {channel!r}: 0..{self.n_channels - 1}")
        with self._lock:
            q = self._targets[channel]
        return q / 4.0 if q else None

    pulses_us = targets_us

    @property
    def errors(self) -> int:
        """The error bits as the board holds them now (not cleared by this read)."""
        return self._errors

    def close(self) -> None:
        """Stop the thread and close the pty pair. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=5.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> MaestroPty:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MaestroPty({self.path})"


# --------------------------------------------------------------------------- lgpio-like PWM


class EmulatedGpioPwm:
    """lgpio-like software servo PWM (a :class:`GpioPwm`): pulse widths per GPIO.

    Checks arguments as lgpio's ``tx_servo`` does (GPIO 0..53, pulse 0 or 500..2500 µs in whole
    microseconds and no longer than the period at the integer frequency, 40..500 Hz), raising
    ValueError for what lgpio refuses. ``bus_error`` makes
    each call fail with OSError ``EIO``.
    """

    def __init__(self) -> None:
        self.bus_error = False
        self.closed = False
        self.calls = 0
        #: monotonic time [s] at the end of the last servo() call and the caller's thread ident
        self.t_servo = -math.inf
        self.servo_thread = 0
        self._lock = threading.Lock()
        self._pulse: dict[int, int] = {}
        self._freq: dict[int, float] = {}

    def servo(self, gpio: int, pulse_us: float, freq_hz: float) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "emulated GPIO chip is closed")
        if self.bus_error:
            raise OSError(errno.EIO, "Input/output error (emulated GPIO failure)")
        if not (isinstance(gpio, int) and 0 <= gpio <= 53):
            raise ValueError(f"GPIO {gpio!r}: 0..53")
        width = int(round(pulse_us))
        if width != 0 and not 500 <= width <= 2500:
            raise ValueError(f"servo pulse {pulse_us!r} µs: 0 (off) or 500..2500")
        if not 40 <= freq_hz <= 500:
            raise ValueError(f"servo frequency {freq_hz!r} Hz: 40..500")
        if width > 1e6 / int(round(freq_hz)):  # lgpio: a pulse must fit in its period
            raise ValueError(f"servo pulse {width} µs longer than the period at "
                             f"{freq_hz:g} Hz ({1e6 / int(round(freq_hz)):.0f} µs)")
        with self._lock:
            self.calls += 1
            self._pulse[gpio] = width
            self._freq[gpio] = float(freq_hz)
            self.servo_thread = threading.get_ident()
            self.t_servo = time.monotonic()

    def pulses_us(self, gpio: int) -> float | None:
        """Pulse width [µs] on ``gpio``, or None when it sends none."""
        with self._lock:
            w = self._pulse.get(gpio, 0)
        return float(w) if w else None

    def freq_hz(self, gpio: int) -> float | None:
        """Pulse frequency [Hz] on ``gpio``, or None when it sends none."""
        with self._lock:
            return self._freq.get(gpio) if self._pulse.get(gpio) else None

    def close(self) -> None:
        with self._lock:
            self._pulse.clear()
        self.closed = True

    def __repr__(self) -> str:
        return "EmulatedGpioPwm()"


# --------------------------------------------------------------------------- shared PCA9685 file
# (one-Pi rig) Two processes on one emulated chip: the unsupported set-up of two single-thimble
# services sharing a servo board, which start-up must not disturb (tested in real processes).

_SHARED_SIZE = 256 + 16  # registers, then restart, halted, pad, wake time (double)


class _FileLock:
    """A thread lock plus an exclusive ``flock`` on the shared file (one transfer at a time
    across processes, as on a real bus)."""

    def __init__(self, fd: int) -> None:
        import fcntl

        self._fcntl = fcntl
        self._fd = fd
        self._t = threading.Lock()

    def __enter__(self) -> _FileLock:
        self._t.acquire()
        self._fcntl.flock(self._fd, self._fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: object) -> None:
        self._fcntl.flock(self._fd, self._fcntl.LOCK_UN)
        self._t.release()


class FileBackedPCA9685(EmulatedPCA9685):
    """An :class:`EmulatedPCA9685` whose registers and internal state live in a file (mmap),
    so every process that opens the same path talks to the same chip. The first opener (empty
    or missing file) powers it on; later openers attach to it as it is. Only the registers and
    the restart/halt state are shared; counters and time stamps stay per process."""

    def __init__(self, path: str | os.PathLike[str], osc_hz: float = 25e6,
                 clock: Clock = time.monotonic) -> None:
        import fcntl
        import mmap

        self.path = os.fspath(path)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            fresh = os.fstat(self._fd).st_size < _SHARED_SIZE
            if fresh:
                os.ftruncate(self._fd, _SHARED_SIZE)
            self._map = mmap.mmap(self._fd, _SHARED_SIZE)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        self._fresh = fresh
        super().__init__(osc_hz=osc_hz, clock=clock)
        self._lock = _FileLock(self._fd)  # type: ignore[assignment]

    def power_cycle(self) -> None:
        if not getattr(self, "_fresh", True):  # attach: keep the running chip's registers
            self._fresh = True  # a later power_cycle() does reset
            self._regs = memoryview(self._map)[:256]  # type: ignore[assignment]
            return
        super().power_cycle()  # fresh registers (a bytearray), flags into the file
        self._map[:256] = bytes(self._regs)
        self._regs = memoryview(self._map)[:256]  # type: ignore[assignment]

    # the restart / halt flags and the wake time are part of the chip: in the file too
    @property
    def _restart(self) -> bool:
        return bool(self._map[256])

    @_restart.setter
    def _restart(self, v: bool) -> None:
        self._map[256] = 1 if v else 0

    @property
    def _halted(self) -> bool:
        return bool(self._map[257])

    @_halted.setter
    def _halted(self, v: bool) -> None:
        self._map[257] = 1 if v else 0

    @property
    def _wake_t(self) -> float:
        import struct

        return struct.unpack_from("d", self._map, 264)[0]

    @_wake_t.setter
    def _wake_t(self, v: float) -> None:
        import struct

        struct.pack_into("d", self._map, 264, v)

    def close(self) -> None:
        try:
            self._regs = bytearray(self._regs)
            self._map.close()
        finally:
            os.close(self._fd)
