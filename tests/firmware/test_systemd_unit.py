"""The shipped systemd unit: what it must say (Type=notify with the watchdog, restart, user and
groups, hardening that still lets the service reach its buses), `systemd-analyze verify` on a
copy rendered into a scratch layout, and `systemd-analyze security` below 3.0 exposure."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath

import pytest

from host.ops.deploy import Layout, render_unit, shipped_unit

SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"
needs_analyze = pytest.mark.skipif(not os.path.exists(SYSTEMD_ANALYZE),
                                   reason="systemd-analyze not installed (package systemd)")


def directives(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of every assignment, in order (keys may repeat)."""
    out, section = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        k, _, v = line.partition("=")
        out.append((section, k.strip(), v.strip()))
    return out


def values(text: str, key: str, section: str = "Service") -> list[str]:
    return [v for s, k, v in directives(text) if s == section and k == key]


def one(text: str, key: str, section: str = "Service") -> str:
    v = values(text, key, section)
    assert len(v) == 1, (key, v)
    return v[0]


UNIT = shipped_unit()


def test_the_unit_is_shipped_in_the_package() -> None:
    src = Path(__file__).resolve().parents[2] / "firmware/pi_thimble/systemd/pi-thimble.service"
    assert UNIT == src.read_text()


def test_notify_watchdog_and_restart() -> None:
    assert one(UNIT, "Type") == "notify"
    assert one(UNIT, "NotifyAccess") == "main"
    wd = one(UNIT, "WatchdogSec")
    assert 1 <= float(wd) <= 10  # the loop pings every WatchdogSec/2
    assert one(UNIT, "Restart") == "on-failure"  # includes a watchdog timeout
    assert one(UNIT, "KillSignal") == "SIGTERM"
    assert float(one(UNIT, "TimeoutStopSec")) >= 2
    assert one(UNIT, "ExecStart").endswith("pi-thimble run --config /etc/pi-thimble/thimble.toml")
    assert "pi-thimble check --config" in one(UNIT, "ExecStartPre")


def test_dedicated_user_in_the_device_groups() -> None:
    assert one(UNIT, "User") == "pi-thimble" and one(UNIT, "Group") == "pi-thimble"
    groups = one(UNIT, "SupplementaryGroups").split()
    assert {"gpio", "spi", "i2c", "dialout"} <= set(groups)


def test_hardening_keeps_what_the_service_needs() -> None:
    for key, want in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                      ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                      ("ProtectKernelTunables", "yes"), ("ProtectKernelModules", "yes"),
                      ("ProtectControlGroups", "yes"), ("DevicePolicy", "closed"),
                      ("CapabilityBoundingSet", ""), ("SystemCallFilter", "@system-service")]:
        assert one(UNIT, key) == want, key
    assert set(one(UNIT, "RestrictAddressFamilies").split()) == {
        "AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK", "AF_CAN"}
    allowed = {v.split()[0] for v in values(UNIT, "DeviceAllow")}
    assert {"char-spi", "char-i2c", "char-gpiochip", "char-ttyACM", "char-ttyAMA"} <= allowed
    assert all(v.split()[1] == "rw" for v in values(UNIT, "DeviceAllow"))
    # what would break the service is not set: SCHED_FIFO, the device groups, /dev nodes
    for key in ("RestrictRealtime", "PrivateUsers", "PrivateDevices", "PrivateNetwork",
                "MemoryDenyWriteExecute"):
        assert not values(UNIT, key), key
    assert one(UNIT, "LimitRTPRIO") and one(UNIT, "StateDirectory") == "pi-thimble"


def test_every_hardening_setting_is_explained() -> None:
    """In the hardening block each setting sits under a comment: every run of setting lines
    directly follows a comment line."""
    lines = UNIT.split("# --- hardening", 1)[1].split("[Install]")[0].splitlines()[1:]
    prev = "# (the section header)"
    for line in (x.strip() for x in lines):
        if line and not line.startswith("#"):
            assert prev, f"no comment above {line!r}"
        prev = line


def test_render_moves_every_path_into_the_layout() -> None:
    lay = Layout(PurePosixPath("/srv/t"))
    text = render_unit(UNIT, lay)
    assert "/opt/pi-thimble" not in text.replace("/srv/t/opt/pi-thimble", "")
    assert one(text, "ExecStart") == (
        "/srv/t/opt/pi-thimble/venv/bin/pi-thimble run --config /srv/t/etc/pi-thimble/thimble.toml")
    assert one(text, "WorkingDirectory") == "/srv/t/var/lib/pi-thimble"
    assert one(text, "ReadWritePaths") == "/srv/t/var/lib/pi-thimble"
    assert render_unit(UNIT, Layout()) == UNIT


def _rendered(tmp_path: Path) -> Path:
    """The unit rendered into a layout under tmp_path with what verify checks in place: the
    ExecStart binary (the real pi-thimble entry point of this environment)."""
    lay = Layout(PurePosixPath(tmp_path / "root"))
    exe = Path(str(lay.executable))
    exe.parent.mkdir(parents=True)
    real = Path(sys.executable).with_name("pi-thimble")
    assert real.exists(), real
    exe.symlink_to(real)
    for d in (lay.etc, lay.state, lay.doc):
        Path(str(d)).mkdir(parents=True, exist_ok=True)
    unit = tmp_path / "pi-thimble.service"
    unit.write_text(render_unit(UNIT, lay))
    return unit


@needs_analyze
def test_systemd_analyze_verify_passes(tmp_path: Path) -> None:
    unit = _rendered(tmp_path)
    r = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    # no warning at all: unknown keys and bad values are only warnings (exit 0), so the
    # output must be empty; nothing here is environment-only (User= need not exist)
    assert r.returncode == 0 and r.stdout + r.stderr == "", r.stdout + r.stderr


@needs_analyze
def test_systemd_analyze_catches_a_broken_unit(tmp_path: Path) -> None:
    """The check above has teeth: a typo and a bad value are reported."""
    unit = _rendered(tmp_path)
    unit.write_text(unit.read_text().replace("WatchdogSec=", "WatchdogSecs=")
                    .replace("DeviceAllow=char-spi rw", "DeviceAllow=char-spi rwz"))
    r = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    err = r.stdout + r.stderr
    assert "Unknown key" in err and "WatchdogSecs" in err and "rwz" in err, err


@needs_analyze
def test_exposure_below_3(tmp_path: Path) -> None:
    unit = _rendered(tmp_path)
    r = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", "--threshold=30",
                        str(unit)], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr
    assert "Overall exposure level for pi-thimble.service" in r.stdout
