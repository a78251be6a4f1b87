"""[[thimbles]] configs (pi_thimble.rig) and the shared hardware of one service
(pi_thimble.multi.open_rig_hardware) over the byte-exact chip emulators."""

from __future__ import annotations

import time

import pytest
from pi_thimble import rig as rig_mod
from pi_thimble.config import loads as load_single
from pi_thimble.errors import ConfigError

BASE = """
[rates]
loop_hz = 100.0
[[links]]
type = "zenoh"
listen = ["tcp/127.0.0.1:7447"]
[hardware]
backend = "emulated"
[hardware.servos]
driver = "{driver}"
"""


def thimble(i: int, tid: int, adc: int, chans: str, key: str = "channels",
            extra: str = "") -> str:
    return f"""
[[thimbles]]
calibration_path = "/tmp/cal-{tid}.json"
{extra}
[thimbles.device]
id = {tid}
name = "t{tid}"
[thimbles.hardware.adc]
channel = {adc}
[thimbles.hardware.servos]
{key} = {chans}
"""


def two(driver: str = "pca9685", a: str = "[0, 1, 2]", b: str = "[4, 5, 6]",
        key: str = "channels", adc_b: int = 1, id_b: int = 2) -> str:
    return (BASE.format(driver=driver) + thimble(0, 1, 0, a, key)
            + thimble(1, id_b, adc_b, b, key))


def test_two_thimbles_share_the_top_level() -> None:
    rig = rig_mod.loads(two())
    assert rig.multi and len(rig.thimbles) == 2
    t1, t2 = rig.thimbles
    assert (t1.device.id, t2.device.id) == (1, 2)
    assert (t1.hardware.adc.channel, t2.hardware.adc.channel) == (0, 1)
    assert (t1.hardware.servos.channels, t2.hardware.servos.channels) == ((0, 1, 2), (4, 5, 6))
    assert t1.links == t2.links and t1.rates == t2.rates
    assert str(t2.calibration_path) == "/tmp/cal-2.json"
    assert rig.select("t2") is t2 and rig.select(1) is t1
    with pytest.raises(ConfigError, match="--thimble"):
        rig.select(None)


def test_single_thimble_config_unchanged() -> None:
    text = BASE.format(driver="pca9685") + "[device]\nid = 5\n"
    rig = rig_mod.loads(text)
    assert not rig.multi and rig.select(None) == load_single(text)


@pytest.mark.parametrize(("text", "field", "allowed"), [
    (two(b="[2, 4, 5]"), "thimbles[1].hardware.servos.channels", "not used by thimbles[0]"),
    (two(adc_b=0), "thimbles[1].hardware.adc.channel", "not used by thimbles[0]"),
    (two(id_b=1), "thimbles[1].device.id", "not used by thimbles[0]"),
    (two(b="[14, 15, 16]"), "thimbles[1].hardware.servos.channels", "0..15"),
    (two(adc_b=8), "thimbles[1].hardware.adc.channel", "0..7"),
    (two("lgpio", "[12, 13, 18]", "[18, 19, 20]", "gpios"),
     "thimbles[1].hardware.servos.gpios", "not used by thimbles[0]"),
])
def test_rig_rules_name_the_field(text: str, field: str, allowed: str) -> None:
    with pytest.raises(ConfigError) as ei:
        rig_mod.loads(text)
    assert ei.value.field == field
    assert allowed in ei.value.allowed


def test_shared_keys_and_per_thimble_keys_are_kept_apart() -> None:
    with pytest.raises(ConfigError) as ei:
        rig_mod.loads(two() + "[device]\nid = 3\n")
    assert ei.value.field == "device"
    bad = BASE.format(driver="pca9685") + thimble(0, 1, 0, "[0, 1, 2]", extra="[thimbles.rates]\n")
    with pytest.raises(ConfigError) as ei:
        rig_mod.loads(bad)
    assert ei.value.field == "thimbles[0].rates"
    bad = BASE.format(driver="pca9685") + thimble(0, 1, 0, "[0, 1, 2]") \
        + "[thimbles.hardware.adc.chip]\n"
    with pytest.raises(ConfigError) as ei:
        rig_mod.loads(bad.replace("[thimbles.hardware.adc.chip]\n", "").replace(
            "channel = 0", "channel = 0\nchip = 'ads1115'"))
    assert ei.value.field == "thimbles[0].hardware.adc.chip"
    serial = two().replace('type = "zenoh"\nlisten = ["tcp/127.0.0.1:7447"]',
                           'type = "serial"\nurl = "loop://"')
    with pytest.raises(ConfigError) as ei:
        rig_mod.loads(serial)
    assert ei.value.field == "links[0].type"


def test_per_thimble_limits_merge_over_the_shared_ones() -> None:
    text = BASE.format(driver="pca9685") + "[limits]\nforce_cap_n = 3.0\n" \
        + thimble(0, 1, 0, "[0, 1, 2]") + thimble(1, 2, 1, "[4, 5, 6]") \
        + "[thimbles.limits]\nforce_cap_n = 2.0\n"
    t1, t2 = rig_mod.loads(text).thimbles
    assert (t1.limits.force_cap_n, t2.limits.force_cap_n) == (3.0, 2.0)


def test_shared_chips_opened_once_and_each_thimble_on_its_channels() -> None:
    from pi_thimble.drivers.servo import PCA9685_PRE_SCALE
    from pi_thimble.multi import open_rig_hardware

    rig = rig_mod.loads(two())
    with open_rig_hardware(rig) as hw:
        pca = hw.shared.pca
        adc = hw.shared.adc_chip
        assert all(v.adc is hw.views[0].adc for v in hw.views)  # one ADC driver
        writes: list[int] = []
        orig = pca._write_reg

        def spy(p: int, b: int) -> None:
            writes.append(p)
            orig(p, b)

        pca._write_reg = spy
        a, b = hw.views
        a.write_pulses((1500.0, 1500.0, 1500.0))
        b.write_pulses((1200.0, 1300.0, 1400.0))
        assert [pca.pulses_us(c) for c in (0, 1, 2)] == pytest.approx([1500.0] * 3, abs=2)
        assert [pca.pulses_us(c) for c in (4, 5, 6)] == pytest.approx([1200, 1300, 1400], abs=2)
        assert pca.pulses_us(3) is None
        b.recover()  # a fault retry of one thimble does not re-initialise the running chip
        b.release()
        assert [pca.pulses_us(c) for c in (0, 1, 2)] == pytest.approx([1500.0] * 3, abs=2)
        assert PCA9685_PRE_SCALE not in writes and pca.violations == []
        # both thimbles' FSR dividers are read through the one MCP3008 in one loop
        n0 = adc.conversions
        vs: list[float] = []
        a.read_volts(vs)
        b.read_volts(vs)
        assert adc.conversions - n0 == 8  # oversample 4, two channels
        assert [e.channel for e in (a.emulator, b.emulator)] == [0, 1]


def test_two_thimbles_one_loop_each_its_own_safety() -> None:
    from pi_thimble.multi import MultiService, open_rig_hardware
    from pi_thimble.protocol import Command, Mode

    rig = rig_mod.loads(two())
    with open_rig_hardware(rig) as hw:
        m = MultiService(rig, hw, [None, None])
        s1, s2 = m.services
        import threading

        t = threading.Thread(target=m.run, kwargs={"duration": 1.5})
        t.start()
        try:
            t_end = time.monotonic() + 1.0
            seq = 0
            while time.monotonic() < t_end:
                seq += 1
                s1.on_message(Command(device_id=1, seq=seq, t_host=time.monotonic(), alpha=0.0,
                                      beta=0.0, d=0.002, ttl=1.0, epoch=s1.epoch))
                s2.on_message(Command(device_id=1, seq=seq, t_host=time.monotonic(), alpha=0.0,
                                      beta=0.0, d=0.002, ttl=1.0, epoch=s2.epoch))  # wrong id
                time.sleep(0.01)
            assert s1.safety.mode == Mode.ACTIVE and s2.safety.mode != Mode.ACTIVE
            assert s2.stats().commands_applied == 0 and s1.stats().commands_applied > 10
            assert s1.stats().periods == s2.stats().periods > 20  # one loop: same periods
        finally:
            m.request_stop()
            t.join(5)


@pytest.mark.parametrize(("driver", "a", "b", "key"), [
    ("pca9685", "[0, 1, 2]", "[4, 5, 6]", "channels"),
    ("maestro", "[0, 1, 2]", "[3, 4, 5]", "channels"),
    ("lgpio", "[12, 13, 18]", "[19, 20, 21]", "gpios"),
])
@pytest.mark.parametrize("chip", ["mcp3008", "ads1115"])
def test_every_chip_combination_is_shared(driver: str, a: str, b: str, key: str,
                                          chip: str) -> None:
    from pi_thimble.multi import open_rig_hardware

    text = two(driver, a, b, key).replace('[hardware.servos]',
                                          f'[hardware.adc]\nchip = "{chip}"\n[hardware.servos]')
    rig = rig_mod.loads(text)
    with open_rig_hardware(rig) as hw:
        v1, v2 = hw.views
        v1.write_pulses((1500.0, 1500.0, 1500.0))
        v2.write_pulses((1200.0, 1300.0, 1400.0))
        if driver == "maestro":
            v2.servos.get_positions_us()  # a round trip: the board has decoded both frames
        assert v1.emulator.pulses_us() == pytest.approx([1500.0] * 3, abs=2)
        assert v2.emulator.pulses_us() == pytest.approx([1200.0, 1300.0, 1400.0], abs=2)
        vs: list[float] = []
        v1.read_volts(vs)
        v2.read_volts(vs)
        assert len(vs) == 8 and all(0.0 <= v < 3.4 for v in vs)


def test_the_two_thimble_example_loads() -> None:
    from pathlib import Path

    ex = Path(__file__).resolve().parents[2] / "firmware" / "examples" / "pi-two-thimbles.toml"
    rig = rig_mod.load(ex)
    assert [(c.device.id, c.device.name) for c in rig.thimbles] == [(1, "thumb"), (2, "index")]
    assert [c.hardware.adc.channel for c in rig.thimbles] == [0, 1]
    assert [c.hardware.servos.channels for c in rig.thimbles] == [(0, 1, 2), (4, 5, 6)]
    assert {str(c.calibration_path) for c in rig.thimbles} == {
        "/var/lib/pi-thimble/calibration-1.json", "/var/lib/pi-thimble/calibration-2.json"}
