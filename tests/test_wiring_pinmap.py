"""The pin map in docs/wiring/README.md is that of the default device config and of the real
Raspberry Pi header.

The tables are parsed from the committed Markdown (not from the generator), and checked against
an independent copy of the official 40-pin pinout below and against ``pi_thimble.config`` (the
shipped defaults and firmware/examples/pi.toml).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from pi_thimble import config

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "docs" / "wiring" / "README.md"
EXAMPLE = ROOT / "firmware" / "examples" / "pi.toml"

#: Official Raspberry Pi 40-pin header: physical pin → BCM GPIO, or the power rail's name.
OFFICIAL: dict[int, int | str] = {
    1: "3V3", 2: "5V", 3: 2, 4: "5V", 5: 3, 6: "GND", 7: 4, 8: 14, 9: "GND", 10: 15,
    11: 17, 12: 18, 13: 27, 14: "GND", 15: 22, 16: 23, 17: "3V3", 18: 24, 19: 10, 20: "GND",
    21: 9, 22: 25, 23: 11, 24: 8, 25: "GND", 26: 7, 27: 0, 28: 1, 29: 5, 30: "GND",
    31: 6, 32: 12, 33: 13, 34: "GND", 35: 19, 36: 16, 37: 26, 38: 20, 39: "GND", 40: 21,
}
#: SPI bus → BCM GPIO of SCLK, MISO, MOSI and of CE0, CE1, ...
SPI = {0: {"SCLK": 11, "MISO": 9, "MOSI": 10, "CE": [8, 7]},
       1: {"SCLK": 21, "MISO": 19, "MOSI": 20, "CE": [18, 17, 16]}}
#: I2C bus → BCM GPIO of SDA, SCL (bus 1 is the header's bus for parts).
I2C = {1: {"SDA": 2, "SCL": 3}}
UART = {"TXD": 14, "RXD": 15}


def table(title: str) -> list[dict[str, str]]:
    """The Markdown table under the heading ``## <title>`` as a list of row dicts."""
    lines = README.read_text("utf-8").splitlines()
    start = lines.index(f"## {title}")
    rows: list[list[str]] = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    assert len(rows) > 2, f"no table under '## {title}'"
    head, body = rows[0], rows[2:]
    return [dict(zip(head, r, strict=True)) for r in body]


def gpio_of(cell: str) -> int | None:
    return None if cell in ("—", "-", "") else int(cell)


@pytest.fixture(scope="module", params=["defaults", "examples/pi.toml"])
def cfg(request: pytest.FixtureRequest) -> Any:
    return config.load() if request.param == "defaults" else config.load(EXAMPLE)


@pytest.fixture(scope="module")
def pinmap() -> list[dict[str, str]]:
    return table("Pin map")


def rows_of(pinmap: list[dict[str, str]], variant: str) -> dict[str, dict[str, str]]:
    rows = {r["signal"]: r for r in pinmap if r["variant"] == variant}
    assert rows, f"no pin map rows for {variant}"
    return rows


def test_header_table_is_the_official_pinout() -> None:
    rows = table("The 40-pin header")
    assert [int(r["pin"]) for r in rows] == list(range(1, 41))
    for r in rows:
        pin = int(r["pin"])
        want = OFFICIAL[pin]
        if isinstance(want, int):
            assert gpio_of(r["BCM GPIO"]) == want, r
            assert r["function"].startswith(f"GPIO{want}"), r
        else:
            assert gpio_of(r["BCM GPIO"]) is None, r
            assert r["function"] == want, r


def test_every_pin_map_row_is_a_real_header_pin(pinmap: list[dict[str, str]]) -> None:
    for r in pinmap:
        pin = int(r["Pi pin"])
        want = OFFICIAL[pin]
        sig = r["signal"]
        if sig in ("3V3", "GND", "5V"):
            assert want == sig, f"{r}: pin {pin} is {want}, not {sig}"
            assert gpio_of(r["BCM GPIO"]) is None, r
        else:
            assert isinstance(want, int), f"{r}: pin {pin} is {want}, not a GPIO"
            assert gpio_of(r["BCM GPIO"]) == want, f"{r}: pin {pin} is GPIO{want}"


def test_mcp3008_rows_follow_the_config(cfg: Any, pinmap: list[dict[str, str]]) -> None:
    a = cfg.hardware.adc
    rows = rows_of(pinmap, "MCP3008")
    bus = SPI[a.spi_bus]
    want = {f"SPI{a.spi_bus} SCLK": bus["SCLK"], f"SPI{a.spi_bus} MISO": bus["MISO"],
            f"SPI{a.spi_bus} MOSI": bus["MOSI"], f"SPI{a.spi_bus} CE{a.spi_device}":
            bus["CE"][a.spi_device]}
    for sig, gpio in want.items():
        assert sig in rows, f"pin map lacks {sig} (config SPI{a.spi_bus} CE{a.spi_device})"
        assert gpio_of(rows[sig]["BCM GPIO"]) == gpio, rows[sig]
        assert OFFICIAL[int(rows[sig]["Pi pin"])] == gpio, rows[sig]
    assert "13 CLK" in rows[f"SPI{a.spi_bus} SCLK"]["part pin"]
    assert "12 DOUT" in rows[f"SPI{a.spi_bus} MISO"]["part pin"]
    assert "11 DIN" in rows[f"SPI{a.spi_bus} MOSI"]["part pin"]
    assert "10 CS" in rows[f"SPI{a.spi_bus} CE{a.spi_device}"]["part pin"]
    assert {"3V3", "GND"} <= set(rows)


@pytest.mark.parametrize("variant, which", [("ADS1115", "adc"), ("PCA9685", "servos")])
def test_i2c_rows_follow_the_config(cfg: Any, pinmap: list[dict[str, str]], variant: str,
                                    which: str) -> None:
    bus = getattr(cfg.hardware, which).i2c_bus
    rows = rows_of(pinmap, variant)
    for line in ("SDA", "SCL"):
        sig = f"I2C{bus} {line}"
        assert sig in rows, f"pin map lacks {sig} for {variant}"
        assert gpio_of(rows[sig]["BCM GPIO"]) == I2C[bus][line], rows[sig]
        assert OFFICIAL[int(rows[sig]["Pi pin"])] == I2C[bus][line], rows[sig]
        assert line in rows[sig]["part pin"], rows[sig]
    assert {"3V3", "GND"} <= set(rows)


def test_lgpio_rows_are_the_config_gpios(cfg: Any, pinmap: list[dict[str, str]]) -> None:
    rows = rows_of(pinmap, "lgpio")
    for k, gpio in enumerate(cfg.hardware.servos.gpios):
        r = rows[f"servo {k + 1} signal"]
        assert gpio_of(r["BCM GPIO"]) == gpio, r
        assert OFFICIAL[int(r["Pi pin"])] == gpio, r
    assert "GND" in rows


def test_maestro_uart_rows(pinmap: list[dict[str, str]]) -> None:
    rows = rows_of(pinmap, "Maestro UART")
    assert gpio_of(rows["UART TXD"]["BCM GPIO"]) == UART["TXD"]
    assert gpio_of(rows["UART RXD"]["BCM GPIO"]) == UART["RXD"]
    assert "RX" in rows["UART TXD"]["part pin"] and "TX" in rows["UART RXD"]["part pin"]
    assert "divider" in rows["UART RXD"]["part pin"]  # the Maestro's TX is 0–5 V


def test_default_set_up_uses_no_pin_twice(cfg: Any, pinmap: list[dict[str, str]]) -> None:
    """The config's ADC and servo output are wired at the same time: no signal pin shared
    (the I2C parts share SDA/SCL by design; power and ground pins may be shared)."""
    fitted = {"mcp3008": "MCP3008", "ads1115": "ADS1115"}[cfg.hardware.adc.chip], {
        "pca9685": "PCA9685", "lgpio": "lgpio", "maestro": "Maestro UART"}[
        cfg.hardware.servos.driver]
    seen: dict[int, str] = {}
    for r in pinmap:
        if r["variant"] not in fitted or gpio_of(r["BCM GPIO"]) is None:
            continue
        pin, sig = int(r["Pi pin"]), r["signal"]
        assert seen.setdefault(pin, sig) == sig, f"pin {pin}: {seen[pin]} and {sig}"


REQUIRED_KEYS = {
    "hardware.adc.chip", "hardware.adc.spi_bus", "hardware.adc.spi_device",
    "hardware.adc.channel", "hardware.adc.i2c_bus", "hardware.adc.i2c_address",
    "hardware.servos.driver", "hardware.servos.i2c_bus", "hardware.servos.i2c_address",
    "hardware.servos.channels", "hardware.servos.freq_hz", "hardware.servos.gpios",
    "hardware.servos.port", "fsr.r_m_ohm",
}


def test_settings_table_is_the_config(cfg: Any) -> None:
    rows = table("Settings the wiring depends on")
    seen = set()
    for r in rows:
        key = r["config key"].strip("`")
        value = tomllib.loads("v = " + r["value"].strip("`"))["v"]
        actual: Any = cfg
        for part in key.split("."):
            actual = getattr(actual, part)
        if isinstance(actual, tuple):
            actual = list(actual)
        assert value == actual, f"{key}: README says {value!r}, config has {actual!r}"
        seen.add(key)
    assert REQUIRED_KEYS <= seen, f"settings table lacks {sorted(REQUIRED_KEYS - seen)}"


def test_addresses_are_shown_in_hex(cfg: Any) -> None:
    rows = {r["config key"].strip("`"): r["value"].strip("`")
            for r in table("Settings the wiring depends on")}
    assert rows["hardware.adc.i2c_address"] == f"0x{cfg.hardware.adc.i2c_address:02X}"
    assert rows["hardware.servos.i2c_address"] == f"0x{cfg.hardware.servos.i2c_address:02X}"


def svg_text(stem: str) -> str:
    """The visible text of a committed SVG figure (tags removed, entities decoded)."""
    raw = (ROOT / "docs" / "wiring" / f"{stem}.svg").read_text("utf-8")
    parts = re.findall(r"<text[^>]*>(.*?)</text>", raw, flags=re.S)
    out = " ".join(re.sub(r"<[^>]+>", " ", p) for p in parts)
    return out.replace("&gt;", ">").replace("&lt;", "<").replace("&amp;", "&")


def test_figures_show_the_config_values(cfg: Any) -> None:
    a, s = cfg.hardware.adc, cfg.hardware.servos
    mcp = svg_text("fsr_mcp3008")
    assert f"/dev/spidev{a.spi_bus}.{a.spi_device}" in mcp
    assert f"SPI{a.spi_bus} CE{a.spi_device}" in mcp
    assert f"into CH{a.channel}" in mcp
    ads = svg_text("fsr_ads1115")
    assert f"I2C{a.i2c_bus}" in ads and f"0x{a.i2c_address:02X}" in ads
    assert f"AIN{a.channel}" in ads
    pca = svg_text("servos_pca9685")
    assert f"I2C{s.i2c_bus} at 0x{s.i2c_address:02X}" in pca
    assert f"{s.freq_hz:g} Hz" in pca
    for ch in s.channels:
        assert f"PWM {ch}" in pca and f"ch {ch}" in pca
    gp = svg_text("servos_lgpio")
    for g in s.gpios:
        assert f"GPIO{g} (3.3 V pulses)" in gp
    assert s.port in svg_text("servos_maestro")
    hdr = svg_text("pi_header")
    for pin in range(1, 41):
        assert re.search(rf"(^|\s){pin}(\s|$)", hdr), f"header figure lacks pin {pin}"
