"""`pi-thimble jog` and `pi-thimble trim` against the emulator; the trim written into configs
(single-thimble [geometry], a rig's [thimbles.geometry])."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from pi_thimble import rig as rig_mod
from pi_thimble.cli import main as cli


def rig_text(tmp: Path) -> str:
    return f"""
[[links]]
type = "zenoh"
listen = ["tcp/127.0.0.1:7447"]
[hardware]
backend = "emulated"
[[thimbles]]
calibration_path = "{tmp / 'c1.json'}"
[thimbles.device]
id = 1
name = "thumb"
[thimbles.hardware.servos]
channels = [0, 1, 2]
[[thimbles]]
calibration_path = "{tmp / 'c2.json'}"
[thimbles.device]
id = 2
name = "index"
[thimbles.hardware.adc]
channel = 1
[thimbles.hardware.servos]
channels = [4, 5, 6]
[thimbles.geometry]
spool_radius_m = 0.011
center_us = [1500.0, 1500.0, 1500.0]
[limits]
force_cap_n = 3.0
"""


BUILT = {"center_us": [1480, 1530, 1500], "direction": [1, -1, 1]}


@pytest.mark.parametrize("which", ["thumb", "index"])
def test_trim_finds_the_emulated_build_and_saves_it(tmp_path: Path, monkeypatch, capsys,
                                                    which: str) -> None:
    monkeypatch.setenv("PI_THIMBLE_EMULATOR_BUILD", json.dumps(BUILT))
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_text(tmp_path))
    before = rig_mod.load(cfg)
    assert cli.main(["trim", "--config", str(cfg), "--thimble", which, "--hardware",
                     "emulated", "--non-interactive"]) == 0
    out = capsys.readouterr().out
    assert "servo 1: centre 1530 µs, direction -1" in out
    after = rig_mod.load(cfg)
    got = after.select(which).geometry
    assert list(got.center_us) == [1480.0, 1530.0, 1500.0] and got.direction == (1, -1, 1)
    other = "index" if which == "thumb" else "thumb"
    assert after.select(other) == before.select(other)  # the other thimble untouched
    assert after.select(which).limits.force_cap_n == 3.0
    assert after.select("index").geometry.spool_radius_m == 0.011
    assert len(list(tmp_path.glob("rig.toml.*.bak"))) == 1


def test_trim_single_config_and_dry_run(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("PI_THIMBLE_EMULATOR_BUILD", json.dumps(BUILT))
    cfg = tmp_path / "one.toml"
    cfg.write_text('[device]\nid = 4\n[hardware]\nbackend = "emulated"\n')
    assert cli.main(["trim", "--config", str(cfg), "--non-interactive", "--dry-run"]) == 0
    assert "not saved" in capsys.readouterr().out
    assert "center_us" not in cfg.read_text()
    assert cli.main(["trim", "--config", str(cfg), "--non-interactive"]) == 0
    g = rig_mod.load(cfg).select(None).geometry
    assert list(g.center_us) == [1480.0, 1530.0, 1500.0] and g.direction == (1, -1, 1)


def test_trim_needs_a_person_on_real_hardware(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "one.toml"
    cfg.write_text('[hardware]\nbackend = "pi"\n')
    assert cli.main(["trim", "--config", str(cfg), "--non-interactive"]) == 2
    assert "--non-interactive" in capsys.readouterr().err


def test_jog_pose_pulses_and_interactive_through_the_limits(tmp_path: Path, monkeypatch,
                                                           capsys) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_text(tmp_path))
    base = ["jog", "--config", str(cfg), "--thimble", "index", "--hardware", "emulated"]
    assert cli.main([*base, "--pose", "0.1,0,0.003", "--hold", "0"]) == 0
    out = capsys.readouterr().out
    assert "jog thimble 2 (index)" in out and "back to the safe pose" in out
    assert cli.main([*base, "--pulses", "2600,1500,900", "--hold", "0"]) == 0
    out = capsys.readouterr().out
    assert "pulses limited to [1000, 2000] µs" in out and "2000.0 1500.0 1000.0" in out
    monkeypatch.setattr("sys.stdin", io.StringIO("pose 2 0 0.01\nbogus\npulses 1500 1500\n"
                                                 "safe\nquit\n"))
    assert cli.main([*base, "--interactive"]) == 0
    out = capsys.readouterr().out
    assert "limited to tilt" in out and "unknown command 'bogus'" in out and "refused" in out
    assert cli.main([*base]) == 2  # nothing asked
