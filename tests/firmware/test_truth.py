"""The emulator's ground truth (pi_thimble.emulator.truth): the file's format, where it is
written (one per thimble, also in a [[thimbles]] service), and that it joins the device's
States exactly. It is for tests and reports: the device never reads it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
from pi_thimble import config, rig
from pi_thimble.device import DeviceService
from pi_thimble.emulator.truth import (
    COLUMNS,
    TruthFormatError,
    TruthRow,
    TruthWriter,
    parse_truth,
    read_truth,
)
from pi_thimble.errors import ConfigError
from pi_thimble.hardware import open_hardware
from pi_thimble.multi import MultiService, open_rig_hardware
from pi_thimble.protocol import Command, CommandMode

ROW = TruthRow(seq=7, t_device=0.07, t_emulator=0.07, force_n=1.25, fsr_force_n=1.31,
               d_m=0.0031, indent_m=0.0025, contact=True)


def test_rows_round_trip_and_a_row_being_written_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "t.truth.csv"
    w = TruthWriter(path, {"device_id": 3, "seed": 9})
    assert not path.exists()  # created at the first row only
    w.write(ROW)
    w.write(dataclasses.replace(ROW, seq=8, indent_m=math.nan, contact=False))
    w.close()
    text = path.read_text()
    assert text.splitlines()[1] == ",".join(COLUMNS)
    truth = read_truth(path)
    assert truth.device_id == 3 and truth.meta["seed"] == "9"
    assert truth.rows[0] == ROW
    assert truth.rows[1].seq == 8 and math.isnan(truth.rows[1].indent_m)
    assert not truth.rows[1].contact
    assert set(truth.by_seq()) == {7, 8}
    # a reader racing the writer: the last line, cut short, is not a row
    assert [r.seq for r in parse_truth(text + "9,0.09,0.0").rows] == [7, 8]


@pytest.mark.parametrize(("text", "where"), [
    ("seq,t_device\n", "line 1"),
    ("# pi_thimble.truth/1 device_id=1\nseq,force_n\n", "line 2"),
    ("# pi_thimble.truth/1 device_id=1\n" + ",".join(COLUMNS) + "\n1,2,3\n", "line 3"),
    ("# pi_thimble.truth/1 device_id=1\n" + ",".join(COLUMNS) + "\n1,x,0,0,0,0,0,1\n",
     "line 3: t_device"),
])
def test_a_file_that_is_not_a_truth_file_is_refused_naming_the_line(text: str,
                                                                    where: str) -> None:
    with pytest.raises(TruthFormatError, match=where):
        parse_truth(text)


def test_the_truth_file_is_beside_the_config_file_by_default(tmp_path: Path) -> None:
    cfg_file = tmp_path / "index.toml"
    cfg_file.write_text("[device]\nid = 42\n")
    cfg = config.load(cfg_file)
    assert config.truth_path(cfg) == tmp_path / "thimble-42.truth.csv"
    assert config.truth_path(config.load()) is None  # the shipped defaults: none
    cfg_file.write_text('[hardware.emulator]\ntruth_file = "runs/{id}.csv"\n')
    assert config.truth_path(config.load(cfg_file)) == tmp_path / "runs" / "1.csv"
    cfg_file.write_text('[hardware.emulator]\ntruth_file = ""\n')
    assert config.truth_path(config.load(cfg_file)) is None
    cfg_file.write_text('[hardware.emulator]\ntruth_file = "t-{seed}.csv"\n')
    with pytest.raises(ConfigError, match=r"hardware\.emulator\.truth_file"):
        config.load(cfg_file)


def _command(dev_id: int, seq: int, t: float, epoch: int) -> Command:
    return Command(device_id=dev_id, seq=seq, t_host=t, alpha=0.0, beta=0.0, d=0.0, ttl=0.1,
                   mode=CommandMode.FORCE, force_target=1.5 if t >= 0.1 else 0.0, epoch=epoch)


def test_one_row_per_state_joined_by_seq(tmp_path: Path) -> None:
    c = config.load()
    path = tmp_path / "one.truth.csv"
    cfg = dataclasses.replace(c, hardware=dataclasses.replace(
        c.hardware, emulator=dataclasses.replace(c.hardware.emulator, truth_file=str(path),
                                                 finger_stiffness_n_m=1000.0)))
    now = [0.0]
    hw = open_hardware(cfg, clock=lambda: now[0])
    states = []
    try:
        dev = DeviceService(cfg, hw, clock=lambda: now[0])
        for k in range(150):
            now[0] = t = k * dev.period
            dev.on_message(_command(cfg.device.id, k + 1, t, dev.epoch))
            st = dev.state(t)
            dev._tick(t)
            states.append((st.seq, t, hw.emulator.physics.force_n, hw.emulator.physics.pose.d))
    finally:
        hw.close()
    truth = read_truth(path)
    assert truth.device_id == cfg.device.id
    assert float(truth.meta["finger_stiffness_n_m"]) == 1000.0
    rows = truth.by_seq()
    # every State has its row (the first command's mode change publishes one State more)
    assert len(truth.rows) == len(states) + 1
    for seq, t, force, d in states:
        r = rows[seq]
        assert (r.t_device, r.force_n, r.d_m) == (pytest.approx(t, abs=1e-6),
                                                  pytest.approx(force, rel=1e-6, abs=1e-9),
                                                  pytest.approx(d, rel=1e-6, abs=1e-12))
    pressed = [r for r in truth.rows if r.contact]
    assert pressed and all(r.force_n > 0.0 for r in pressed)
    assert all(r.fsr_force_n > 0.0 for r in pressed if r.force_n > 0.25)  # above its break
    assert pressed[-1].indent_m == pytest.approx(pressed[-1].force_n / 1000.0, rel=0.05)


RIG = """
[hardware]
backend = "emulated"
[[links]]
type = "zenoh"
listen = ["tcp/127.0.0.1:7447"]
[[thimbles]]
calibration_path = "cal-11.json"
[thimbles.device]
id = 11
name = "thumb"
[thimbles.hardware.adc]
channel = 0
[thimbles.hardware.servos]
channels = [0, 1, 2]
[thimbles.hardware.emulator]
seed = 11
[[thimbles]]
calibration_path = "cal-12.json"
[thimbles.device]
id = 12
name = "index"
[thimbles.hardware.adc]
channel = 1
[thimbles.hardware.servos]
channels = [4, 5, 6]
[thimbles.hardware.emulator]
seed = 12
"""


def test_a_two_thimble_service_writes_one_truth_file_per_thimble(tmp_path: Path) -> None:
    r = rig.loads(RIG, base_dir=tmp_path, source=str(tmp_path / "thimbles.toml"))
    now = [0.0]
    hw = open_rig_hardware(r, clock=lambda: now[0])
    try:
        multi = MultiService(r, hw, [None, None], clock=lambda: now[0])
        for k in range(60):
            now[0] = t = k * multi.period
            for s in multi.services:
                s.on_message(_command(s.device_id, k + 1, t, s.epoch))
                s._tick(t)
        seqs = {s.device_id: s.state(0.0).seq for s in multi.services}
    finally:
        hw.close()
    for dev_id in (11, 12):
        truth = read_truth(tmp_path / f"thimble-{dev_id}.truth.csv")
        assert truth.device_id == dev_id
        assert truth.meta["seed"] == str(dev_id)
        assert [row.seq for row in truth.rows] == list(range(seqs[dev_id]))


def test_two_thimbles_cannot_share_a_truth_file(tmp_path: Path) -> None:
    text = RIG.replace('backend = "emulated"\n',
                       'backend = "emulated"\n[hardware.emulator]\ntruth_file = "x.csv"\n')
    with pytest.raises(ConfigError, match=r"thimbles\[1\]\.hardware\.emulator\.truth_file"):
        rig.loads(text, base_dir=tmp_path)
