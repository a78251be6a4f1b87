"""`pi-thimble` as a subprocess: help texts, check, calibrate (emulator), info local/remote."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pi_thimble.fsr import load_calibration, volts_from_force

pytestmark = pytest.mark.timeout(120)


def cli(*args: str, timeout: float = 60.0, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pi_thimble.cli", *args], capture_output=True,
                          text=True, timeout=timeout, input=stdin)


#: the flags docs/cli.md's table gives each pi-thimble subcommand
DOCUMENTED_FLAGS = {
    "run": ["--hardware", "--connect", "--listen", "--mode", "--zenoh-config",
            "--multicast-scouting", "--tls-dir", "--insecure"],
    "check": ["--json"],
    "info": ["--json", "--remote", "--connect", "--tls-dir"],
    "bench": ["--json", "--no-progress", "--check", "--realtime-priority", "--seconds"],
    "calibrate": ["--weights", "--non-interactive", "--output", "--force"],
}


def _subparsers(parser: Any) -> dict[str, Any]:
    import argparse

    return next(a.choices for a in parser._actions
                if isinstance(a, argparse._SubParsersAction))


def test_every_subcommand_explains_itself(capsys: Any) -> None:
    """Each subcommand's --help (the tool's own parser, in this process) names every option
    its parser accepts, each with a help text, and every flag docs/cli.md gives it; the
    top-level help lists every subcommand with a description."""
    import argparse

    from pi_thimble.cli.main import build_parser, main

    subs = _subparsers(build_parser())
    assert set(DOCUMENTED_FLAGS) <= set(subs), sorted(subs)
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    top = capsys.readouterr().out
    assert done.value.code == 0
    for name in subs:
        assert re.search(rf"^ +{name} +\S", top, re.M), (name, top)
    for name, sp in subs.items():
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert done.value.code == 0 and f"usage: pi-thimble {name}" in text, name
        for action in sp._actions:
            if not action.option_strings or "-h" in action.option_strings:
                continue
            assert action.help and action.help != argparse.SUPPRESS, (name, action.dest)
            assert any(o in text for o in action.option_strings), (name, action.option_strings)
        for flag in DOCUMENTED_FLAGS.get(name, []):
            assert flag in text, (name, flag)


def test_check_emulated_passes_and_reports(tmp_path: Path) -> None:
    cfg = tmp_path / "d.toml"
    cfg.write_text(f'calibration_path = "{tmp_path / "cal.json"}"\n'
                   '[hardware]\nbackend = "emulated"\n')
    r = cli("check", "--config", str(cfg), "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] is True
    assert rep["hardware"]["describe"]["adc"]["chip"] == "MCP3008"
    assert rep["hardware"]["describe"]["servos"]["chip"] == "PCA9685"
    assert rep["calibration"]["present"] is False


def test_check_and_run_refuse_a_bad_config_naming_the_field(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[rates]\nloop_hz = 1000\n")
    for sub in ("check", "run"):
        r = cli(sub, "--config", str(cfg))
        assert r.returncode == 2
        assert "rates.loop_hz" in r.stderr and "1000" in r.stderr and "10.0..500.0" in r.stderr
    cfg.write_text("[hardware.adc]\nchanel = 1\n")
    r = cli("check", "--config", str(cfg))
    assert r.returncode == 2 and "hardware.adc.chanel" in r.stderr


def test_check_pi_backend_fails_cleanly_without_hardware(tmp_path: Path) -> None:
    r = cli("check", "--hardware", "pi")
    assert r.returncode == 1
    assert "FAILED" in r.stdout and "Traceback" not in r.stderr


@pytest.mark.parametrize(("chip", "driver"), [("mcp3008", "pca9685"), ("ads1115", "maestro")])
def test_calibrate_non_interactive_recovers_the_emulated_fsr(tmp_path: Path, chip: str,
                                                              driver: str) -> None:
    from pi_thimble.emulator.physics import FsrParams, ThimblePhysics
    from pi_thimble.kinematics import PlatformGeometry

    out = tmp_path / "cal.json"
    cfg = tmp_path / "d.toml"
    cfg.write_text(f'calibration_path = "{out}"\n[hardware]\nbackend = "emulated"\n'
                   f'[hardware.adc]\nchip = "{chip}"\n[hardware.servos]\ndriver = "{driver}"\n'
                   f'[hardware.emulator]\nseed = 5\n')
    r = cli("calibrate", "--config", str(cfg), "--weights", "0.5,1,2,5", "--non-interactive")
    assert r.returncode == 0, r.stdout + r.stderr
    cal = load_calibration(out)
    assert cal.is_fitted and cal.n_points == 4
    truth = ThimblePhysics(PlatformGeometry(), FsrParams(), seed=5).true_params
    assert cal.n == pytest.approx(truth.n, rel=0.03)
    # the fitted curve gives the emulated part's force within the FSR's ±2 % repeatability
    for f in (0.5, 1.0, 3.0, 5.0):
        g_true = f**truth.m / truth.k_ohm
        v_true = 3.3 / (1.0 + 1.0 / (g_true * 10_000.0))
        assert volts_from_force(f, cal) == pytest.approx(v_true, rel=0.04), f


def test_calibrate_interactive_aborts_without_writing(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    r = cli("calibrate", "--hardware", "emulated", "--output", str(out), stdin="")
    assert r.returncode == 1 and "aborted" in r.stdout
    assert not out.exists()


def test_info_local_and_remote(tmp_path: Path, service_factory, host_factory) -> None:
    r = cli("info", "--json")
    assert r.returncode == 0, r.stderr
    local = json.loads(r.stdout)
    assert local["protocol_version"] == 2 and local["firmware_version"]
    assert local["geometry_hash"].startswith("0x")
    svc = service_factory()
    host_factory(svc)  # the service is up and publishing
    cfg = svc.tmp / "device.toml"
    r = cli("info", "--config", str(cfg), "--remote", "--connect", svc.endpoint, "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    remote = json.loads(r.stdout)
    assert remote["device_id"] == svc.device_id and remote["name"] == "hil"
    assert remote["geometry_hash"] == local["geometry_hash"]
    assert remote["limits"]["force_cap_n"] == 1.8  # the config's name, no float32 noise
    # one layout locally and remotely: the same keys
    r = cli("info", "--config", str(cfg), "--json")
    here = json.loads(r.stdout)
    assert set(here["limits"]) == set(remote["limits"]) and here["limits"] == remote["limits"]
    assert set(remote["calibration"]) <= set(here["calibration"])
