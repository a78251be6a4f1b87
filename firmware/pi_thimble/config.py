"""The device's one TOML config file → validated, frozen dataclasses.

Every problem raises :class:`pi_thimble.errors.ConfigError` naming the dotted field, the value
and what is allowed; unknown keys are errors too, so a typo never passes silently.
The reference of every field (unit, default, range) is docs/device.md; the shipped defaults are
``pi_thimble/default.toml`` and a real-Pi example is ``firmware/examples/pi.toml``.

Tables: ``[device]``, ``[rates]``, ``[safety]``, ``[[links]]``, ``[hardware]`` (with
``[hardware.adc]``, ``[hardware.servos]``, ``[hardware.emulator]``), ``[geometry]`` (the fields of
``pi_thimble.kinematics.PlatformGeometry``), ``[limits]`` (the fields of
``pi_thimble.limits.DeviceLimits``), ``[fsr]`` (the divider) and the top-level
``calibration_path``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from pi_thimble import defaults
from pi_thimble import security as sec
from pi_thimble.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from pi_thimble.kinematics import PlatformGeometry
    from pi_thimble.limits import DeviceLimits

#: Where the shipped defaults live (inside the package).
DEFAULT_CONFIG_NAME = "default.toml"

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")
_STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1000000)
_CAN_BITRATES = (125_000, 250_000, 500_000, 1_000_000)
_CAN_INTERFACES = ("socketcan", "virtual", "slcan", "pcan", "kvaser", "seeedstudio")
_ADS1115_PGA_V = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256)
_ADS1115_RATES = (8, 16, 32, 64, 128, 250, 475, 860)


# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class DeviceSection:
    """Identity of this thimble."""

    id: int = 1  #: device id on every link (u16)
    name: str = "thimble"  #: human name, ≤ 16 bytes UTF-8 (sent in Info)


@dataclass(frozen=True)
class RatesSection:
    """Loop timing."""

    loop_hz: float = 100.0  #: device loop rate [Hz], 10..500
    realtime_priority: int = 0  #: SCHED_FIFO priority of the loop thread, 1..90 (0 = off)


@dataclass(frozen=True)
class SafetySection:
    """Watchdog, safe-pose ramp, force-cap release and fault retry (docs/device.md, safety
    rules)."""

    watchdog_s: float = defaults.WATCHDOG_S  #: no valid command for this long → SAFE [s]
    safe_ramp_s: float = defaults.SAFE_RAMP_S  #: ramp time from the held pose to the safe pose [s]
    force_release_ratio: float = defaults.FORCE_RELEASE_RATIO  #: FORCE_CAP clears below this [-]
    force_hold_s: float = defaults.FORCE_HOLD_S  #: …held below it this long [s]
    retry_backoff_s: tuple[float, ...] = defaults.RETRY_BACKOFF_S  #: FAULT retry delays [s]
    resync_s: float = 1.0  #: after this long without an accepted command, any seq is new [s]


@dataclass(frozen=True)
class TlsSection:
    """``[links.tls]``: this thimble's mutual-TLS identity (PEM files; docs/security.md)."""

    ca: str = "/etc/pi-thimble/tls/ca.pem"  #: the project CA certificate
    cert: str = "/etc/pi-thimble/tls/cert.pem"  #: this thimble's certificate
    key: str = "/etc/pi-thimble/tls/key.pem"  #: its private key (mode 0600)
    verify_name: bool = True  #: check a server's certificate SAN when connecting


@dataclass(frozen=True)
class AclSection:
    """``[links.acl]``: Zenoh access control on the device's own session."""

    enabled: bool = True  #: with mutual TLS: only ``command_from`` may put commands
    command_from: tuple[str, ...] = ("pt-host",)  #: certificate CNs allowed to command


@dataclass(frozen=True)
class ZenohLinkConfig:
    """A Zenoh link (keys ``<prefix>/thimble/<id>/...``)."""

    kind: Literal["zenoh"] = "zenoh"
    mode: Literal["peer", "client", "router"] = "peer"
    connect: tuple[str, ...] = ()  #: endpoints to connect to, e.g. tcp/127.0.0.1:7447
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  #: endpoints to listen on
    prefix: str = "pt"  #: key-expression prefix (pi_thimble.links.zenoh_link.DEFAULT_PREFIX)
    multicast_scouting: bool = False  #: keep off: explicit endpoints only
    #: "mtls" (mutual TLS + ACL, tls/ endpoints) or "none" (plain; loopback, or explicit)
    security: Literal["mtls", "none"] = "none"
    tls: TlsSection | None = None  #: the identity's files (security = "mtls")
    acl: AclSection = field(default_factory=AclSection)


@dataclass(frozen=True)
class SerialLinkConfig:
    """A serial link (COBS + CRC-16 frames)."""

    kind: Literal["serial"] = "serial"
    url: str = "/dev/ttyUSB0"  #: a device path, a pty path or loop://
    baud: int = 115200  #: [bit/s]


@dataclass(frozen=True)
class CanLinkConfig:
    """A CAN link (classic 8-byte frames)."""

    kind: Literal["can"] = "can"
    interface: str = "socketcan"  #: python-can interface name
    channel: str = "can0"  #: interface channel
    bitrate: int = 500_000  #: [bit/s]


LinkConfig = ZenohLinkConfig | SerialLinkConfig | CanLinkConfig


@dataclass(frozen=True)
class AdcConfig:
    """The ADC that reads the FSR divider."""

    chip: Literal["mcp3008", "ads1115"] = "mcp3008"
    spi_bus: int = 0  #: /dev/spidev<bus>.<device> (MCP3008)
    spi_device: int = 0
    spi_speed_hz: int = 1_000_000  #: SPI clock [Hz] (MCP3008: ≤ 1.35 MHz at 2.7 V)
    i2c_bus: int = 1  #: /dev/i2c-<bus> (ADS1115)
    i2c_address: int = 0x48  #: ADS1115 address 0x48..0x4B
    channel: int = 0  #: ADC input (MCP3008 0..7, ADS1115 0..3)
    oversample: int = 4  #: ADC reads averaged per loop period
    vref: float = 3.3  #: MCP3008 reference [V]
    pga_v: float = 4.096  #: ADS1115 full scale [V]
    data_rate: int = 860  #: ADS1115 samples per second


@dataclass(frozen=True)
class ServoConfig:
    """The servo output (three channels: servo k pulls the wire of platform vertex k)."""

    driver: Literal["pca9685", "maestro", "lgpio"] = "pca9685"
    i2c_bus: int = 1  #: PCA9685 /dev/i2c-<bus>
    i2c_address: int = 0x40  #: PCA9685 address 0x40..0x7F
    port: str = "/dev/ttyACM0"  #: Maestro command port
    baud: int = 115200  #: Maestro baud [bit/s]
    gpios: tuple[int, int, int] = (12, 13, 18)  #: lgpio BCM pins
    gpio_chip: int = 0  #: lgpio gpiochip number
    channels: tuple[int, int, int] = (0, 1, 2)  #: PCA9685 / Maestro channels
    freq_hz: float = 50.0  #: servo frame rate [Hz]


@dataclass(frozen=True)
class FaultSwitches:
    """Emulator fault switches (settable at run time through ``faults_file``)."""

    stuck_servo: int = -1  #: index 0..2 of a servo that no longer moves, -1: none
    fsr_open: bool = False  #: FSR lead open: the divider node reads 0 V
    bus_error: bool = False  #: every chip NAKs / fails its transfers
    extra_noise: float = 0.0  #: extra ADC-input noise, standard deviation [V]
    finger_removed: bool = False  #: no finger in the thimble: no contact force


DRAWN: float = -1.0  #: an emulator finger/FSR field with this value is drawn from the seed


@dataclass(frozen=True)
class EmulatorConfig:
    """Only for ``backend = "emulated"``: the thimble emulator behind the chip interfaces."""

    seed: int = 0  #: random seed of the physics (FSR spread, noise, the finger drawn)
    faults_file: str = ""  #: JSON file polled for fault switches ("" = none)
    status_file: str = ""  #: JSON file the emulator writes its physics state to ("" = none)
    #: CSV file of the emulated finger's true force per State ("" = none; ``{id}`` is the
    #: device id). Ground truth for tests and reports: the device never reads it.
    truth_file: str = ""
    faults: FaultSwitches = field(default_factory=FaultSwitches)  #: switches at start
    # The emulated finger and FSR part (pi_thimble.emulator.physics.FINGER_RANGES): each
    # field set to DRAWN (-1) is drawn from its documented range by the seed.
    finger_stiffness_n_m: float = DRAWN  #: finger pad stiffness [N/m], 50..10000
    finger_damping_n_s_m: float = DRAWN  #: finger pad damping [N·s/m], 0..50
    contact_gap_m: float = DRAWN  #: platform travel before it touches the pad [m], 0..0.003
    finger_motion_m: float = DRAWN  #: amplitude of the finger's own motion into the pad [m]
    finger_motion_hz: float = DRAWN  #: its frequency [Hz], 0.01..5
    fsr_part_spread: float = 0.06  #: FSR part-to-part spread: k drawn in ±this [-], 0..0.5
    fsr_drift_per_decade: float = DRAWN  #: FSR creep: conductance +x per decade of time [-]


@dataclass(frozen=True)
class HardwareConfig:
    """Which hardware: the real buses on a Pi, or the emulator."""

    backend: Literal["pi", "emulated"] = "emulated"
    adc: AdcConfig = field(default_factory=AdcConfig)
    servos: ServoConfig = field(default_factory=ServoConfig)
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)


@dataclass(frozen=True)
class FsrConfig:
    """The FSR voltage divider: V_out = V+ / (1 + R_FSR / R_M) (docs/hardware.md)."""

    r_m_ohm: float = 10_000.0  #: divider resistor R_M [Ω]
    v_supply: float = 3.3  #: divider supply V+ [V]
    filter_hz: float = 20.0  #: force low-pass cutoff [Hz]


@dataclass(frozen=True)
class Config:
    """The whole validated device config."""

    device: DeviceSection
    rates: RatesSection
    safety: SafetySection
    links: tuple[LinkConfig, ...]
    hardware: HardwareConfig
    geometry: PlatformGeometry
    limits: DeviceLimits
    fsr: FsrConfig
    calibration_path: Path
    source: str = "<defaults>"  #: where it was loaded from

    @property
    def watchdog_s(self) -> float:
        """Watchdog time [s]."""
        return self.safety.watchdog_s

    @property
    def period_s(self) -> float:
        """Loop period [s]."""
        return 1.0 / self.rates.loop_hz


# ----------------------------------------------------------------------------- readers


class _Table:
    """One TOML table being read; remembers which keys were used."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path, data, "a table")
        self.data = dict(data)
        self.path = path
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def sub(self, key: str) -> _Table:
        return _Table(self.raw(key, {}), self.name(key))

    def integer(self, key: str, default: int, lo: int, hi: int, *, hex_: bool = False) -> int:
        v = self.raw(key, default)
        shown = f"0x{lo:02X}..0x{hi:02X}" if hex_ else f"{lo}..{hi}"
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(self.name(key), v, f"an integer {shown}")
        return v

    def number(self, key: str, default: float, lo: float, hi: float, unit: str = "") -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(self.name(key), v, f"a number {lo}..{hi} {unit}".rstrip())
        v = float(v)
        if not math.isfinite(v) or not lo <= v <= hi:
            raise ConfigError(self.name(key), v, f"a number {lo}..{hi} {unit}".rstrip())
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise ConfigError(self.name(key), v, "true or false")
        return v

    def string(self, key: str, default: str, *, allow_empty: bool = True) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str) or (not allow_empty and not v):
            raise ConfigError(self.name(key), v, "a non-empty string" if not allow_empty else
                              "a string")
        return v

    def choice(self, key: str, default: Any, allowed: tuple[Any, ...]) -> Any:
        v = self.raw(key, default)
        if isinstance(v, bool) or v not in allowed:
            raise ConfigError(self.name(key), v, " | ".join(repr(a) for a in allowed))
        return v

    def int_list(self, key: str, default: tuple[int, ...], n: int, lo: int, hi: int,
                 distinct: bool = True) -> tuple[int, ...]:
        v = self.raw(key, list(default))
        ok = (isinstance(v, list | tuple) and len(v) == n
              and all(isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi
                      for x in v)
              and (not distinct or len(set(v)) == n))
        if not ok:
            what = "distinct " if distinct else ""
            raise ConfigError(self.name(key), v, f"a list of {n} {what}integers {lo}..{hi}")
        return tuple(v)

    def str_list(self, key: str, default: tuple[str, ...],
                 check: Callable[[str], bool], allowed: str) -> tuple[str, ...]:
        v = self.raw(key, list(default))
        if not isinstance(v, list | tuple) or not all(isinstance(x, str) and check(x) for x in v):
            raise ConfigError(self.name(key), v, allowed)
        return tuple(v)

    def finish(self) -> None:
        """Unknown keys are errors."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            key = extra[0]
            known = ", ".join(sorted(self.used)) or "(none)"
            raise ConfigError(self.name(key), self.data[key], f"known keys here: {known}")


def _device(t: _Table) -> DeviceSection:
    d = DeviceSection()
    name = t.string("name", d.name, allow_empty=False)
    if len(name.encode("utf-8")) > 16:
        raise ConfigError(t.name("name"), name, "at most 16 bytes of UTF-8")
    out = DeviceSection(id=t.integer("id", d.id, 0, 0xFFFF), name=name)
    t.finish()
    return out


def _rates(t: _Table) -> RatesSection:
    out = RatesSection(
        loop_hz=t.number("loop_hz", RatesSection.loop_hz, 10.0, 500.0, "Hz"),
        realtime_priority=t.integer("realtime_priority", RatesSection.realtime_priority, 0, 90),
    )
    t.finish()
    return out


def _safety(t: _Table, loop_hz: float) -> SafetySection:
    d = SafetySection()
    period = 1.0 / loop_hz
    wd = t.number("watchdog_s", d.watchdog_s, 0.005, 1.0, "s")
    if wd < 2.0 * period:
        raise ConfigError(t.name("watchdog_s"), wd,
                          f"at least two loop periods ({2.0 * period:.4f} s at {loop_hz} Hz)")
    backoff_raw = t.raw("retry_backoff_s", list(d.retry_backoff_s))
    if (not isinstance(backoff_raw, list | tuple) or not backoff_raw
            or not all(isinstance(x, int | float) and not isinstance(x, bool)
                       and 0.001 <= x <= 60.0 for x in backoff_raw)):
        raise ConfigError(t.name("retry_backoff_s"), backoff_raw,
                          "a non-empty list of delays 0.001..60 s")
    out = SafetySection(
        watchdog_s=wd,
        safe_ramp_s=t.number("safe_ramp_s", d.safe_ramp_s, 0.0, 0.1, "s"),
        force_release_ratio=t.number("force_release_ratio", d.force_release_ratio, 0.1, 0.95),
        force_hold_s=t.number("force_hold_s", d.force_hold_s, 0.0, 10.0, "s"),
        retry_backoff_s=tuple(float(x) for x in backoff_raw),
        resync_s=t.number("resync_s", d.resync_s, 0.1, 60.0, "s"),
    )
    t.finish()
    return out


def _endpoint_ok(s: str) -> bool:
    return bool(_ENDPOINT_RE.match(s))


def _link(t: _Table, base_dir: Path | None = None) -> LinkConfig:
    kind = t.choice("type", "zenoh", ("zenoh", "serial", "can"))
    out: LinkConfig
    if kind == "zenoh":
        d = ZenohLinkConfig()
        allowed = "a list of endpoints like 'tcp/127.0.0.1:7447'"
        prefix = t.string("prefix", d.prefix, allow_empty=False)
        if any(c in prefix for c in "*$#? ") or prefix.startswith("/") or prefix.endswith("/"):
            raise ConfigError(t.name("prefix"), prefix,
                              "a key expression without wildcards or leading/trailing '/'")
        connect = t.str_list("connect", d.connect, _endpoint_ok, allowed)
        listen = t.str_list("listen", d.listen, _endpoint_ok, allowed)
        security, tls, acl = _link_security(t, (*connect, *listen), base_dir)
        out = ZenohLinkConfig(
            mode=t.choice("mode", d.mode, ("peer", "client", "router")),
            connect=connect,
            listen=listen,
            prefix=prefix,
            multicast_scouting=t.boolean("multicast_scouting", d.multicast_scouting),
            security=security,
            tls=tls,
            acl=acl,
        )
        if out.mode == "client" and not out.connect:
            raise ConfigError(t.name("connect"), [], "at least one endpoint in client mode")
    elif kind == "serial":
        d2 = SerialLinkConfig()
        out = SerialLinkConfig(url=t.string("url", d2.url, allow_empty=False),
                               baud=t.choice("baud", d2.baud, _STANDARD_BAUDS))
    else:
        d3 = CanLinkConfig()
        out = CanLinkConfig(interface=t.choice("interface", d3.interface, _CAN_INTERFACES),
                            channel=t.string("channel", d3.channel, allow_empty=False),
                            bitrate=t.choice("bitrate", d3.bitrate, _CAN_BITRATES))
    t.finish()
    return out


def _link_security(t: _Table, endpoints: tuple[str, ...], base_dir: Path | None
                   ) -> tuple[Any, TlsSection | None, AclSection]:
    """``security``, ``[links.tls]`` and ``[links.acl]`` of a Zenoh link (docs/security.md).

    security defaults to "mtls" when a ``[links.tls]`` table is given, to "none" when every
    endpoint is on loopback; a non-loopback endpoint needs one of them explicitly. "mtls"
    needs the table and tls/ (or quic/) endpoints only; "none" off loopback logs a loud
    WARNING (every load: `pi-thimble run` and `pi-thimble check`).
    """
    has_tls = t.has("tls")
    raw = t.raw("security", None)
    if raw is None:
        exposed = sec.unauthenticated_exposure(endpoints, tls=False)
        if not has_tls and exposed:
            raise ConfigError(t.name("security"), None,
                              f"'mtls' (with [links.tls]) or 'none' set explicitly for the "
                              f"non-loopback endpoint {exposed[0]}")
        raw = "mtls" if has_tls else "none"
    if raw not in sec.SECURITY_MODES:
        raise ConfigError(t.name("security"), raw, " | ".join(repr(m) for m in sec.SECURITY_MODES))
    tls: TlsSection | None = None
    if has_tls:
        tt = t.sub("tls")
        d = TlsSection()

        def path(key: str, default: str) -> str:
            v = tt.string(key, default, allow_empty=False)
            p = Path(os.path.expandvars(v)).expanduser()
            return str(base_dir / p if not p.is_absolute() and base_dir is not None else p)

        tls = TlsSection(ca=path("ca", d.ca), cert=path("cert", d.cert), key=path("key", d.key),
                         verify_name=tt.boolean("verify_name", d.verify_name))
        tt.finish()
    at = t.sub("acl")
    da = AclSection()
    cns = at.str_list("command_from", da.command_from, lambda x: bool(x.strip()),
                      "a list of certificate common names, e.g. ['pt-host']")
    acl = AclSection(enabled=at.boolean("enabled", da.enabled), command_from=cns)
    at.finish()
    if raw == "mtls":
        if tls is None:
            raise ConfigError(t.name("tls"), None, "a [links.tls] table (ca, cert, key) with "
                              "security = 'mtls'")
        plain = sec.plain_endpoints(endpoints)
        if plain:
            raise ConfigError(t.name("listen" if plain[0] not in t.raw("connect", []) else
                                     "connect"), plain[0],
                              "tls/<host>:<port> endpoints with security = 'mtls'")
        if acl.enabled and not acl.command_from:
            raise ConfigError(t.name("acl.command_from"), [], "at least one host CN")
    else:
        if tls is not None:
            raise ConfigError(t.name("security"), raw, "'mtls' when [links.tls] is given")
        tls_eps = [e for e in endpoints if not sec.plain_endpoints([e])]
        if tls_eps:
            raise ConfigError(t.name("security"), raw,
                              f"'mtls' with [links.tls] for the TLS endpoint {tls_eps[0]}")
        sec.warn_unauthenticated(sec.unauthenticated_exposure(endpoints, tls=False),
                                 f"the device's Zenoh link ({t.path})")
    return raw, tls, acl


def _links(raw: Any, base_dir: Path | None = None) -> tuple[LinkConfig, ...]:
    if raw is None:
        return (ZenohLinkConfig(),)
    if not isinstance(raw, list) or not raw:
        raise ConfigError("links", raw, "a non-empty array of tables ([[links]])")
    out = tuple(_link(_Table(item, f"links[{i}]"), base_dir) for i, item in enumerate(raw))
    return out


def _adc(t: _Table) -> AdcConfig:
    d = AdcConfig()
    chip = t.choice("chip", d.chip, ("mcp3008", "ads1115"))
    out = AdcConfig(
        chip=chip,
        spi_bus=t.integer("spi_bus", d.spi_bus, 0, 6),
        spi_device=t.integer("spi_device", d.spi_device, 0, 3),
        spi_speed_hz=t.integer("spi_speed_hz", d.spi_speed_hz, 10_000, 3_600_000),
        i2c_bus=t.integer("i2c_bus", d.i2c_bus, 0, 31),
        i2c_address=t.integer("i2c_address", d.i2c_address, 0x48, 0x4B, hex_=True),
        channel=t.integer("channel", d.channel, 0, 7 if chip == "mcp3008" else 3),
        oversample=t.integer("oversample", d.oversample, 1, 64),
        vref=t.number("vref", d.vref, 0.5, 5.5, "V"),
        pga_v=t.choice("pga_v", d.pga_v, _ADS1115_PGA_V),
        data_rate=t.choice("data_rate", d.data_rate, _ADS1115_RATES),
    )
    t.finish()
    return out


def _servos(t: _Table) -> ServoConfig:
    d = ServoConfig()
    driver = t.choice("driver", d.driver, ("pca9685", "maestro", "lgpio"))
    out = ServoConfig(
        driver=driver,
        i2c_bus=t.integer("i2c_bus", d.i2c_bus, 0, 31),
        i2c_address=t.integer("i2c_address", d.i2c_address, 0x40, 0x7F, hex_=True),
        port=t.string("port", d.port, allow_empty=False),
        baud=t.choice("baud", d.baud, _STANDARD_BAUDS),
        gpios=t.int_list("gpios", d.gpios, 3, 0, 27),  # type: ignore[arg-type]
        gpio_chip=t.integer("gpio_chip", d.gpio_chip, 0, 15),
        channels=t.int_list("channels", d.channels, 3, 0,  # type: ignore[arg-type]
                            15 if driver == "pca9685" else 23),
        freq_hz=t.number("freq_hz", d.freq_hz, 40.0, 200.0, "Hz"),
    )
    t.finish()
    return out


def _faults(t: _Table) -> FaultSwitches:
    d = FaultSwitches()
    out = FaultSwitches(
        stuck_servo=t.integer("stuck_servo", d.stuck_servo, -1, 2),
        fsr_open=t.boolean("fsr_open", d.fsr_open),
        bus_error=t.boolean("bus_error", d.bus_error),
        extra_noise=t.number("extra_noise", d.extra_noise, 0.0, 3.3, "V"),
        finger_removed=t.boolean("finger_removed", d.finger_removed),
    )
    t.finish()
    return out


def parse_faults(data: Mapping[str, Any], path: str = "faults") -> FaultSwitches:
    """Validate a fault-switch table (used for the emulator's run-time faults file)."""
    return _faults(_Table(data, path))


#: the truth file of an emulated thimble whose config file does not name one: beside the
#: config file (a config built in memory writes none)
DEFAULT_TRUTH_FILE = "thimble-{id}.truth.csv"


def _truth_file(t: _Table, base_dir: Path | None) -> str:
    """``truth_file``: "" (none) or a path, ``{id}`` standing for the device id; relative paths
    resolve against the config file's folder."""
    raw = t.string("truth_file", DEFAULT_TRUTH_FILE if base_dir is not None else "")
    if not raw:
        return ""
    if raw.replace("{id}", "").count("{") or raw.replace("{id}", "").count("}"):
        raise ConfigError(t.name("truth_file"), raw, 'a path; "{id}" is the only placeholder '
                          '(the device id), "" for none')
    p = Path(os.path.expandvars(raw)).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return str(p)


def truth_path(cfg: Config) -> Path | None:
    """The emulated thimble's truth file (``hardware.emulator.truth_file`` with ``{id}``
    replaced by the device id), None for none."""
    tf = cfg.hardware.emulator.truth_file
    return Path(tf.replace("{id}", str(cfg.device.id))) if tf else None


def _emulator(t: _Table, base_dir: Path | None = None) -> EmulatorConfig:
    d = EmulatorConfig()
    out = EmulatorConfig(
        seed=t.integer("seed", d.seed, 0, 2**32 - 1),
        faults_file=t.string("faults_file", d.faults_file),
        status_file=t.string("status_file", d.status_file),
        truth_file=_truth_file(t, base_dir),
        faults=_faults(t.sub("faults")),
        finger_stiffness_n_m=_drawn(t, "finger_stiffness_n_m", 50.0, 10_000.0, "N/m"),
        finger_damping_n_s_m=_drawn(t, "finger_damping_n_s_m", 0.0, 50.0, "N s/m"),
        contact_gap_m=_drawn(t, "contact_gap_m", 0.0, 0.003, "m"),
        finger_motion_m=_drawn(t, "finger_motion_m", 0.0, 0.002, "m"),
        finger_motion_hz=_drawn(t, "finger_motion_hz", 0.01, 5.0, "Hz"),
        fsr_part_spread=t.number("fsr_part_spread", d.fsr_part_spread, 0.0, 0.5),
        fsr_drift_per_decade=_drawn(t, "fsr_drift_per_decade", 0.0, 0.2),
    )
    t.finish()
    return out


def _drawn(t: _Table, key: str, lo: float, hi: float, unit: str = "") -> float:
    """An emulator field: DRAWN (-1, the default: drawn from the seed) or a number lo..hi."""
    v = t.raw(key, DRAWN)
    if not isinstance(v, bool) and isinstance(v, int | float) and float(v) == DRAWN:
        return DRAWN
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
            or not lo <= float(v) <= hi:
        raise ConfigError(t.name(key), v, f"-1 (drawn from the seed) or a number {lo}..{hi} "
                          f"{unit}".rstrip())
    return float(v)


def _hardware(t: _Table, base_dir: Path | None = None) -> HardwareConfig:
    out = HardwareConfig(
        backend=t.choice("backend", HardwareConfig.backend, ("pi", "emulated")),
        adc=_adc(t.sub("adc")),
        servos=_servos(t.sub("servos")),
        emulator=_emulator(t.sub("emulator"), base_dir),
    )
    t.finish()
    return out


def _fsr(t: _Table, loop_hz: float) -> FsrConfig:
    d = FsrConfig()
    out = FsrConfig(
        r_m_ohm=t.number("r_m_ohm", d.r_m_ohm, 100.0, 1e7, "ohm"),
        v_supply=t.number("v_supply", d.v_supply, 1.0, 5.5, "V"),
        filter_hz=t.number("filter_hz", d.filter_hz, 0.5, loop_hz / 2.0, "Hz"),
    )
    t.finish()
    return out


_D = TypeVar("_D", bound="DataclassInstance")


def build_dataclass(cls: type[_D], t: _Table) -> _D:
    """Build a frozen dataclass of another module (geometry, limits) from a table.

    Unknown keys are errors; an integer where the default is a float becomes a float and lists
    become tuples; the class's own validation errors are re-raised as ConfigError naming the
    dotted field.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw: dict[str, Any] = {}
    for key, value in t.data.items():
        if key not in fields:
            raise ConfigError(t.name(key), value, f"known keys here: {', '.join(sorted(fields))}")
        default = fields[key].default
        if isinstance(value, bool) or isinstance(value, str | dict):
            raise ConfigError(t.name(key), value, f"a number or list of numbers like {default!r}")
        if isinstance(value, list):
            value = tuple(value)
        elif isinstance(default, float) and isinstance(value, int):
            value = float(value)
        kw[key] = value
    try:
        return cls(**kw)
    except ConfigError as exc:
        if exc.field.startswith(f"{t.path}."):
            raise
        raise ConfigError(f"{t.path}.{exc.field}", exc.value, exc.allowed) from exc
    except (TypeError, ValueError) as exc:
        raise ConfigError(t.path, kw, f"valid {cls.__name__} fields ({exc})") from exc


def _geometry(t: _Table) -> PlatformGeometry:
    from pi_thimble.kinematics import PlatformGeometry  # numpy: deferred (every CLI loads config)

    return build_dataclass(PlatformGeometry, t)


def _limits(t: _Table) -> DeviceLimits:
    from pi_thimble.limits import DeviceLimits  # numpy: deferred (every CLI loads config)

    return build_dataclass(DeviceLimits, t)


def _calibration_path(raw: Any, base: Path | None, device_id: int) -> Path:
    if raw is None:
        raw = f"~/.local/state/pi-thimble/calibration-{device_id}.json"
    if not isinstance(raw, str) or not raw:
        raise ConfigError("calibration_path", raw, "a non-empty path string")
    p = Path(os.path.expandvars(raw)).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    return p


_TOP_KEYS = ("device", "rates", "safety", "links", "hardware", "geometry", "limits", "fsr",
             "calibration_path")


def from_dict(data: Mapping[str, Any], *, base_dir: Path | None = None,
              source: str = "<dict>") -> Config:
    """Validate a parsed TOML document; relative paths resolve against ``base_dir``."""
    top = _Table(data, "")
    device = _device(top.sub("device"))
    rates = _rates(top.sub("rates"))
    safety = _safety(top.sub("safety"), rates.loop_hz)
    links = _links(top.raw("links", None), base_dir)
    hardware = _hardware(top.sub("hardware"), base_dir)
    geometry = _geometry(top.sub("geometry"))
    limits = _limits(top.sub("limits"))
    fsr = _fsr(top.sub("fsr"), rates.loop_hz)
    cal = _calibration_path(top.raw("calibration_path", None), base_dir, device.id)
    top.finish()
    return Config(device=device, rates=rates, safety=safety, links=links, hardware=hardware,
                  geometry=geometry, limits=limits, fsr=fsr, calibration_path=cal, source=source)


def parse_toml(text: str, source: str = "<string>") -> dict[str, Any]:
    """TOML text → a dict; ConfigError naming the file when it is not valid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<file>", f"valid TOML ({exc})") from exc


def loads(text: str, *, base_dir: Path | None = None, source: str = "<string>") -> Config:
    """Parse and validate TOML text."""
    return from_dict(parse_toml(text, source), base_dir=base_dir, source=source)


def default_text() -> str:
    """The shipped default.toml, as text."""
    return resources.files("pi_thimble").joinpath(DEFAULT_CONFIG_NAME).read_text("utf-8")


def load(path: str | os.PathLike[str] | None = None) -> Config:
    """Load a config file (None: the shipped defaults)."""
    if path is None:
        return loads(default_text(), base_dir=None, source=f"pi_thimble/{DEFAULT_CONFIG_NAME}")
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except OSError as exc:
        raise ConfigError("--config", str(p), f"a readable TOML file ({exc.strerror})") from exc
    return loads(text, base_dir=p.resolve().parent, source=str(p))


def with_overrides(cfg: Config, **sections: Any) -> Config:
    """A copy with whole sections replaced (e.g. ``hardware=...``): used by CLI flags."""
    return dataclasses.replace(cfg, **sections)
