"""`pi-thimble calibrate` never loses a calibration (refuse without --force, timestamped
backup when forced, output checked before the first weight)."""

from __future__ import annotations

import json
from pathlib import Path

from pi_thimble.cli import main as cli


def calibrate(out: Path, *extra: str) -> int:
    return cli.main(["calibrate", "--hardware", "emulated", "--non-interactive",
                     "--samples", "10", "--output", str(out), *extra])


def test_existing_calibration_refused_without_force(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cal.json"
    assert calibrate(out) == 0
    first = out.read_text()
    capsys.readouterr()
    assert calibrate(out) == 2
    err = capsys.readouterr()
    assert "--output" in err.err and "--force" in err.err
    assert "weight" not in err.out.lower()  # refused before the procedure started
    assert out.read_text() == first and list(tmp_path.iterdir()) == [out]


def test_forced_replacement_keeps_a_timestamped_backup(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cal.json"
    assert calibrate(out, "--serial", "A") == 0
    first = out.read_text()
    assert calibrate(out, "--force", "--serial", "B") == 0
    assert calibrate(out, "--force", "--serial", "C") == 0
    backups = list(tmp_path.glob("cal.json.*.bak"))
    assert len(backups) == 2
    assert first in [b.read_text() for b in backups]
    assert sorted(json.loads(b.read_text())["unit_serial"] for b in backups) == ["A", "B"]
    assert json.loads(out.read_text())["unit_serial"] == "C"
    assert "previous calibration kept as" in capsys.readouterr().out


def test_unwritable_output_refused_before_the_weights(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # the output's folder cannot be created (even by root)
    assert calibrate(blocker / "cal.json") == 2
    r = capsys.readouterr()
    assert "writable" in r.err and "weight" not in r.out.lower()


def test_output_folder_is_created(tmp_path: Path) -> None:
    out = tmp_path / "new" / "deeper" / "cal.json"
    assert calibrate(out) == 0 and out.is_file()
