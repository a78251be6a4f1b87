"""pi_thimble.hardware over the emulator, and pi_thimble.emulator.device's fault switches."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest
from pi_thimble import config
from pi_thimble.emulator.device import FAULTS_ENV, write_faults
from pi_thimble.errors import BusError, ConfigError
from pi_thimble.hardware import open_hardware


def _cfg(tmp_path=None, chip="mcp3008", driver="pca9685", **emu):
    c = config.load()
    hw = dataclasses.replace(
        c.hardware, backend="emulated",
        adc=dataclasses.replace(c.hardware.adc, chip=chip),
        servos=dataclasses.replace(c.hardware.servos, driver=driver),
        emulator=dataclasses.replace(c.hardware.emulator, **emu))
    return dataclasses.replace(c, hardware=hw)


def _eventually(get, ok, timeout: float = 2.0):
    deadline = time.monotonic() + timeout
    while True:
        v = get()
        if ok(v) or time.monotonic() > deadline:
            return v
        time.sleep(0.005)


@pytest.mark.parametrize(("chip", "driver"), [("mcp3008", "pca9685"), ("ads1115", "maestro"),
                                              ("mcp3008", "lgpio"), ("ads1115", "pca9685")])
def test_emulated_backend_runs_the_real_drivers(chip: str, driver: str) -> None:
    with open_hardware(_cfg(chip=chip, driver=driver)) as hw:
        assert hw.backend == "emulated"
        assert type(hw.adc).__name__ == chip.upper()
        volts: list[float] = []
        hw.read_volts(volts)
        assert len(volts) == 4 and all(0.0 <= v < 0.01 for v in volts)  # unloaded FSR
        hw.write_pulses((1500.0, 1400.0, 1600.0))
        want = [1500.0, 1400.0, 1600.0]
        got = _eventually(hw.emulator.pulses_us, lambda g: None not in g)  # Maestro: a thread
        assert got == pytest.approx(want, abs=5.0)  # PCA9685: 4.9 µs steps
        hw.release()
        assert _eventually(hw.emulator.pulses_us, lambda g: g == [None] * 3) == [None] * 3
    hw.close()  # idempotent


def test_pressing_gives_force_voltage_and_bus_error_raises(tmp_path) -> None:
    from pi_thimble import kinematics

    cfg = _cfg()
    with open_hardware(cfg) as hw:
        emu = hw.emulator
        p = kinematics.inverse_kinematics(cfg.geometry, 0.0, 0.0, 0.004).pulses_us.tolist()
        hw.write_pulses(p)
        t = emu._t
        for k in range(1, 60):  # advance the emulator's clock by hand: 0.6 s
            emu.advance(t + 0.01 * k)
        fg = emu.physics.finger  # drawn from the seed, not the host's 500 N/m
        want = fg.stiffness_n_m * (0.004 + emu.physics.finger_offset_m() - fg.contact_gap_m)
        assert emu.physics.force_n == pytest.approx(want, rel=0.05, abs=0.05)
        volts: list[float] = []
        hw.read_volts(volts)
        assert min(volts) > 1.0
        emu.set_fault("bus_error", True)
        with pytest.raises(BusError):
            hw.read_volts([])
        with pytest.raises(BusError):
            hw.write_pulses(p)
        emu.set_fault("bus_error", False)
        hw.recover()
        hw.read_volts([])


def test_faults_file_is_polled_and_status_written(tmp_path) -> None:
    ff, sf = tmp_path / "faults.json", tmp_path / "status.json"
    with open_hardware(_cfg(faults_file=str(ff), status_file=str(sf))) as hw:
        emu = hw.emulator
        emu.poll(0.0)  # no file yet: nothing changes
        assert emu.faults == config.FaultSwitches()
        write_faults(ff, fsr_open=True, stuck_servo=2)
        emu.poll(0.1)
        assert emu.faults.fsr_open and emu.faults.stuck_servo == 2
        assert emu.physics.faults.fsr_open and emu.physics.servos[2].stuck
        st = json.loads(sf.read_text())
        assert st["faults"]["fsr_open"] is True and "d" in st and "force_n" in st
        ff.write_text('{"fsr_opn": true}')  # a typo: logged, ignored
        emu.poll(0.2)
        assert emu.faults.fsr_open
        ff.unlink()  # file removed: all faults off
        emu.poll(0.3)
        assert emu.faults == config.FaultSwitches()
        with pytest.raises(ConfigError):
            emu.set_fault("nope", True)


def test_faults_from_environment(monkeypatch) -> None:
    monkeypatch.setenv(FAULTS_ENV, '{"finger_removed": true}')
    with open_hardware(_cfg()) as hw:
        assert hw.emulator.faults.finger_removed
    monkeypatch.setenv(FAULTS_ENV, "{not json")
    with pytest.raises(ConfigError):
        open_hardware(_cfg())


def test_the_pi_side_never_imports_the_emulator_or_host_code() -> None:
    import subprocess
    import sys

    code = ("import sys, pi_thimble.cli.main, pi_thimble.device, pi_thimble.hardware, "
            "pi_thimble.bench, pi_thimble.config;"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('sim', 'host', 'mujoco')];"
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
