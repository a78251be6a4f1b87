"""The pi-thimble wheel: built offline from firmware/, only its light dependencies in METADATA,
installable into a clean venv (constrained by firmware/requirements-pi.lock) that then holds no
host dependency, runs `pi-thimble --help`, and carries its own emulator: `pi-thimble run
--hardware emulated` from that venv alone serves a thimble that a host in another process (this
test, with the host's environment) discovers, commands and hears back from."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from host.ops.deploy import build_wheel, firmware_source, wheel_digest, wheel_metadata

pytestmark = pytest.mark.timeout(300)

FIRMWARE = firmware_source()
LOCK = FIRMWARE / "requirements-pi.lock"
#: distributions that must never reach the Pi (host, simulation, plotting, recording, mocap)
HOST_ONLY = ("mujoco", "matplotlib", "mcap", "qtm-rt", "qtm_rt", "thimble-host", "thimble_host",
             "psutil", "cryptography", "schemdraw", "pytest", "hypothesis", "ruff")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_wheel(FIRMWARE, tmp_path_factory.mktemp("wheel"))


@dataclass
class CleanVenv:
    path: Path
    install_s: float

    def bin(self, name: str) -> str:
        return str(self.path / "bin" / name)


@pytest.fixture(scope="module")
def clean_venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[CleanVenv]:
    """A fresh venv (no system site packages) with the wheel and its deps from PyPI, pinned by
    the Pi lock; built once per session."""
    venv = tmp_path_factory.mktemp("cleanvenv") / "venv"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    r = subprocess.run([str(venv / "bin/python"), "-m", "pip", "install", "--quiet",
                        "--disable-pip-version-check", "-c", str(LOCK), str(wheel)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    yield CleanVenv(venv, time.monotonic() - t0)


def test_metadata_lists_only_the_light_dependencies(wheel: Path) -> None:
    meta = wheel_metadata(wheel)
    assert meta["Name"] == ["pi-thimble"]
    reqs = meta.get("Requires-Dist", [])
    unconditional = sorted(r for r in reqs if "extra ==" not in r)
    assert unconditional == ["eclipse-zenoh==1.10.2", "numpy>=1.24"], unconditional
    extras = {r.split(";")[0].strip() for r in reqs if "extra ==" in r}
    assert {e.split("==")[0] for e in extras} == {"spidev", "smbus2", "pyserial", "python-can",
                                                 "lgpio"}
    text = " ".join(reqs).lower()
    for banned in HOST_ONLY:
        assert banned not in text, banned
    # every pin in the extras is the lock's pin
    lock = {ln.split("==")[0].lower(): ln.strip() for ln in LOCK.read_text().splitlines()
            if "==" in ln and not ln.startswith("#")}
    for e in extras:
        assert lock[e.split("==")[0].lower()] == e, e


def test_wheel_holds_the_package_and_its_unit_only(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"pi_thimble", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}"
                    ".dist-info"}, tops
    assert "pi_thimble/systemd/pi-thimble.service" in names
    assert "pi_thimble/default.toml" in names and "pi_thimble/sdnotify.py" in names
    # the command line is a package: the dispatcher, `python -m`, a module per subcommand
    assert {f"pi_thimble/cli/{m}.py" for m in ("__init__", "__main__", "main", "common", "run",
                                              "check", "calibrate", "jog", "trim", "info",
                                              "bench")} <= set(names), names


def _rewrite(src: Path, dst: Path, *, date_time: tuple[int, ...] | None = None,
             change: str | None = None) -> Path:
    """A copy of the wheel with other zip timestamps, or one member's content changed."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if date_time is not None:
                info.date_time = date_time
            zout.writestr(info, data + b"\n# changed\n" if info.filename == change else data)
    return dst


def test_the_digest_ignores_zip_timestamps(wheel: Path, tmp_path: Path) -> None:
    """The digest covers names and contents, not timestamps (that two real builds of the same
    tree agree is shown by the deploy re-run in hil_tests/test_deploy_ssh.py: 'unchanged')."""
    later = _rewrite(wheel, tmp_path / "later.whl", date_time=(2031, 1, 2, 3, 4, 6))
    assert later.read_bytes() != wheel.read_bytes()
    assert wheel_digest(later) == wheel_digest(wheel)
    changed = _rewrite(wheel, tmp_path / "changed.whl", change="pi_thimble/cli/main.py")
    assert wheel_digest(changed) != wheel_digest(wheel)


def test_clean_venv_has_no_host_dependency(clean_venv: CleanVenv) -> None:
    r = subprocess.run([clean_venv.bin("python"), "-m", "pip", "list", "--format=freeze",
                        "--disable-pip-version-check"], capture_output=True, text=True,
                       timeout=60, check=True)
    names = {ln.split("==")[0].lower() for ln in r.stdout.splitlines() if ln}
    for banned in HOST_ONLY:
        assert banned not in names, banned
    assert {"pi-thimble", "eclipse-zenoh", "numpy"} <= names
    # nothing beyond the wheel, its two dependencies and the venv's own tools
    assert names - {"pi-thimble", "eclipse-zenoh", "numpy", "pip", "setuptools", "wheel"} == \
        set(), names
    print(f"clean venv + wheel install: {clean_venv.install_s:.1f} s")


def test_clean_venv_runs_the_cli(clean_venv: CleanVenv, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    r = subprocess.run([clean_venv.bin("pi-thimble"), "--help"], capture_output=True, text=True,
                       timeout=60, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "run" in r.stdout and "check" in r.stdout and "calibrate" in r.stdout
    # the real backend without the buses fails cleanly as well (no spidev/smbus2 here)
    r = subprocess.run([clean_venv.bin("pi-thimble"), "check", "--hardware", "pi"],
                       capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert r.returncode == 1 and "FAILED" in r.stdout and "Traceback" not in r.stderr, \
        r.stdout + r.stderr


def test_clean_venv_serves_an_emulated_thimble_to_a_host(clean_venv: CleanVenv,
                                                          tmp_path: Path) -> None:
    """The Pi wheel alone runs the emulated service; a host in this process commands it."""
    import socket

    from pi_thimble.protocol import Mode, State
    from pi_thimble.zenoh_config import make_config

    from host.bridge.client import ThimbleClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "thimble.toml"
    cfg.write_text(f"""
calibration_path = "{tmp_path / 'calibration.json'}"
[device]
id = 5
[[links]]
type = "zenoh"
listen = ["{endpoint}"]
prefix = "wheel"
[hardware]
backend = "emulated"
""")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    log_path = tmp_path / "service.log"
    with log_path.open("wb") as log_f:
        proc = subprocess.Popen([clean_venv.bin("pi-thimble"), "run", "--config", str(cfg)],
                                stdout=log_f, stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    client = None
    try:
        client = ThimbleClient.open("zenoh", 5, config=make_config(mode="peer",
                                                                   connect=[endpoint]),
                                    prefix="wheel")
        deadline = time.monotonic() + 60.0
        active: State | None = None
        while time.monotonic() < deadline and proc.poll() is None:
            client.command(0.0, 0.0, 0.002)
            st = client.poll()
            if st is not None and st.mode == Mode.ACTIVE and st.d > 0.0015:
                active = st
                break
            time.sleep(0.01)
        assert active is not None, log_path.read_text()
        info = client.info(timeout=5.0)
        assert info is not None and info.device_id == 5, info
    finally:
        if client is not None:
            client.close()
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    assert "Traceback" not in log_path.read_text(), log_path.read_text()
