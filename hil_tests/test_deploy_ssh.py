"""`thimble-host deploy` end to end: a real sshd on 127.0.0.1 (started here), a scratch target
directory, --init none, the device on the emulator; alive on Zenoh, re-run safe, bad config
refused before anything is copied.

Needs Debian's openssh-server (`make test` installs it as root); skipped with the reason only
when /usr/sbin/sshd is missing and we are not root. As root the deploy logs in as root;
otherwise the test's sshd runs as this user and lets only this user in.
"""

from __future__ import annotations

import argparse
import os
import pwd
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from pi_thimble.net import free_port as _free_port

pytestmark = pytest.mark.timeout(400)

SSHD = Path("/usr/sbin/sshd")
PREFIX = "deploy"
DEVICE_ID = 5


@dataclass
class Sshd:
    """A running sshd and the client options that reach it."""

    proc: subprocess.Popen[bytes]
    port: int
    user: str
    key: Path
    known_hosts: Path
    log: Path

    def deploy_args(self) -> list[str]:
        return [f"{self.user}@127.0.0.1", "--port", str(self.port), "--identity", str(self.key),
                "--ssh-config", "/dev/null", "--known-hosts", str(self.known_hosts),
                "--ssh-option", "StrictHostKeyChecking=yes"]

    def accepted(self) -> int:
        """Sessions accepted so far (from sshd's log)."""
        return self.log.read_text(errors="replace").count("Accepted publickey")


@pytest.fixture(scope="module")
def sshd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sshd]:
    root = os.geteuid() == 0
    if not SSHD.exists():
        if not root:
            pytest.skip("/usr/sbin/sshd missing and not root: `sudo make test` (or apt-get "
                        "install openssh-server) enables this test")
        pytest.fail("/usr/sbin/sshd missing: `make test` installs openssh-server as root")
    # as root the test logs in as root; otherwise sshd runs as this user and can only let
    # this user in (UsePAM no, StrictModes no, files in tmp)
    user = "root" if root else pwd.getpwuid(os.geteuid()).pw_name
    tmp = tmp_path_factory.mktemp("sshd")
    for name in ("host_key", "client_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", name, "-f",
                        str(tmp / name)], check=True, timeout=30)
    (tmp / "authorized_keys").write_text((tmp / "client_key.pub").read_text())
    port = _free_port()
    host_pub = (tmp / "host_key.pub").read_text().split()
    (tmp / "known_hosts").write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
    cfg = tmp / "sshd_config"
    cfg.write_text(f"""
Port {port}
ListenAddress 127.0.0.1
HostKey {tmp / 'host_key'}
PidFile {tmp / 'sshd.pid'}
AuthorizedKeysFile {tmp / 'authorized_keys'}
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
UsePAM no
StrictModes no
Subsystem sftp internal-sftp
LogLevel VERBOSE
""")
    if root:
        os.makedirs("/run/sshd", mode=0o755, exist_ok=True)  # sshd's privilege separation dir
    log = tmp / "sshd.log"
    with open(log, "wb") as logf:
        proc = subprocess.Popen([str(SSHD), "-D", "-e", "-f", str(cfg)], stdout=logf,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20.0
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"sshd exited ({proc.returncode}): {log.read_text()}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"sshd not listening: {log.read_text()}") from None
                time.sleep(0.05)
        yield Sshd(proc, port, user, tmp / "client_key", tmp / "known_hosts", log)
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def _device_toml(target: Path, port: int, name: str = "deployed", loop_hz: float = 100.0,
                 tls: bool = False) -> str:
    """The device config; with ``tls`` mutual TLS with the files deploy --credentials puts in
    <target>/etc/pi-thimble/tls/."""
    etc = target / "etc/pi-thimble/tls"
    sec = (f'security = "mtls"\n[links.tls]\nca = "{etc / "ca.pem"}"\n'
           f'cert = "{etc / "cert.pem"}"\nkey = "{etc / "key.pem"}"\n'
           '[links.acl]\ncommand_from = ["pt-host"]\n') if tls else ""
    return f"""
calibration_path = "{target / 'var/lib/pi-thimble/calibration.json'}"
[device]
id = {DEVICE_ID}
name = "{name}"
[rates]
loop_hz = {loop_hz}
[[links]]
type = "zenoh"
mode = "peer"
listen = ["{'tls' if tls else 'tcp'}/127.0.0.1:{port}"]
prefix = "{PREFIX}"
{sec}[hardware]
backend = "emulated"
"""


def _deploy(sshd: Sshd, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli.main", "deploy",
                           *sshd.deploy_args(), *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _processes(marker: str) -> list[int]:
    """Live (non-zombie) `pi-thimble run` processes whose command line holds ``marker``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if marker in cmd and " run " in cmd and state != "Z":
            out.append(int(d.name))
    return out


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


def _stop(pid: int, timeout: float = 15.0) -> None:
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout
    while not _gone(pid):
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            break
        time.sleep(0.05)


class Observer:
    """An independent Zenoh host peer: the device's States and its Info."""

    def __init__(self, endpoint: str, tls_dir: Path | None = None) -> None:
        from pi_thimble import zenoh_config
        from pi_thimble.links.zenoh_link import ZenohLink

        ap = argparse.ArgumentParser()
        zenoh_config.add_zenoh_arguments(ap)
        flags = ["--connect", endpoint] + (["--tls-dir", str(tls_dir)] if tls_dir else [])
        conf = zenoh_config.config_from(ap.parse_args(flags), None)
        self.states: list[object] = []
        self._lock = threading.Lock()
        self.link = ZenohLink(conf, prefix=PREFIX, role="host", device_id=DEVICE_ID,
                              on_message=self._on)

    def _on(self, msg: object) -> None:
        from pi_thimble.protocol import State

        if isinstance(msg, State):
            with self._lock:
                self.states.append(msg)

    def wait_state(self, timeout: float = 20.0) -> object:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.states:
                    return self.states[-1]
            time.sleep(0.02)
        raise AssertionError(f"no State from device {DEVICE_ID} within {timeout} s")

    def close(self) -> None:
        self.link.close()


def _observe(endpoint: str, tls_dir: Path | None = None) -> tuple[object, object]:
    obs = Observer(endpoint, tls_dir)
    try:
        state = obs.wait_state()
        info = None
        for _ in range(10):
            info = obs.link.request_info(timeout=1.0)
            if info is not None:
                break
        return state, info
    finally:
        obs.close()


def test_deploy_over_ssh_alive_and_rerun_safe(sshd: Sshd, tmp_path: Path) -> None:
    from pi_thimble import __version__

    target = tmp_path / "target"
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "device.toml"
    cfg.write_text(_device_toml(target, port))
    config_marker = str(target / "etc/pi-thimble/thimble.toml")
    pidfile = target / "var/lib/pi-thimble/pi-thimble.pid"
    common = ["--config", str(cfg), "--target-dir", str(target), "--init", "none",
              "--alive-timeout", "60"]
    try:
        t0 = time.monotonic()
        r = _deploy(sshd, *common)
        t_first = time.monotonic() - t0
        assert r.returncode == 0, r.stdout + r.stderr
        out = r.stdout
        for step in range(1, 7):
            assert f"[{step}/6]" in out, out
        assert "venv " in out and ": created" in out
        assert "wheel pi_thimble-" in out and "installed" in out
        assert f"alive: device {DEVICE_ID} (deployed) on Zenoh via {endpoint}" in out
        assert f"deployed pi-thimble {__version__} to {sshd.user}@127.0.0.1:{sshd.port}" in out
        # the layout
        assert (target / "opt/pi-thimble/venv/bin/pi-thimble").is_file()
        assert (target / "etc/pi-thimble/thimble.toml").read_text() == cfg.read_text()
        assert (target / "opt/pi-thimble/wheels/requirements-pi.lock").is_file()
        pid1 = int(pidfile.read_text())
        assert _processes(config_marker) == [pid1]
        # an independent Zenoh client sees it too
        state, info = _observe(endpoint)
        assert state.device_id == DEVICE_ID  # type: ignore[attr-defined]
        assert info is not None and info.name == "deployed"
        assert info.firmware_version == __version__
        # the target venv has no host dependency
        pkgs = subprocess.run([str(target / "opt/pi-thimble/venv/bin/python"), "-m", "pip",
                               "list", "--format=freeze"], capture_output=True, text=True,
                              timeout=60).stdout.lower()
        for banned in ("mujoco", "matplotlib", "mcap", "qtm", "psutil", "cryptography"):
            assert banned not in pkgs, pkgs

        # re-run, now with mutual TLS: the device's credentials from `thimble-host keys`
        # copied with --credentials, the alive check over TLS with the host's identity. The
        # wheels and dependencies are kept, the config is updated, the old process stopped,
        # one new process runs the new config, alive again.
        keys = tmp_path / "keys"
        for cmd in (["init"], ["issue", "deployed"]):
            k = subprocess.run([sys.executable, "-m", "host.cli.main", "keys", *cmd,
                                "--dir", str(keys)], capture_output=True, text=True, timeout=60)
            assert k.returncode == 0, k.stdout + k.stderr
        cfg.write_text(_device_toml(target, port, name="redeployed", tls=True))
        endpoint = f"tls/127.0.0.1:{port}"
        t0 = time.monotonic()
        r2 = _deploy(sshd, *common, "--credentials", str(keys / "devices/deployed"),
                     "--tls-dir", str(keys))
        t_second = time.monotonic() - t0
        assert r2.returncode == 0, r2.stdout + r2.stderr
        out2 = r2.stdout
        assert ": kept (Python" in out2
        assert "wheel pi_thimble-" in out2 and "-none-any.whl: unchanged" in out2
        assert ": installed" not in out2  # nothing reinstalled
        assert "dependencies: unchanged" in out2 and "thimble.toml: updated" in out2
        assert f"previous process {pid1}: stopped (SIGTERM)" in out2
        assert f"alive: device {DEVICE_ID} (redeployed) on Zenoh via {endpoint}" in out2
        tls = target / "etc/pi-thimble/tls"
        assert "tls: " in out2 and (tls / "key.pem").stat().st_mode & 0o777 == 0o600
        for f in ("ca.pem", "cert.pem", "key.pem"):
            assert (tls / f).read_bytes() == (keys / "devices/deployed" / f).read_bytes()
        pid2 = int(pidfile.read_text())
        assert pid2 != pid1 and _gone(pid1)
        assert _processes(config_marker) == [pid2]
        state, info = _observe(endpoint, keys)
        assert info is not None and info.name == "redeployed"
        log = (target / "var/lib/pi-thimble/pi-thimble.log").read_text()
        assert "signal SIGTERM: stopping" in log  # the first process shut down cleanly
        print(f"{out}\n{out2}\ndeploy: first {t_first:.1f} s, re-run {t_second:.1f} s")
    finally:
        if pidfile.exists():
            _stop(int(pidfile.read_text()))
        for pid in _processes(config_marker):
            _stop(pid)
    assert _processes(config_marker) == []


def test_deploy_refuses_a_bad_config_before_ssh(sshd: Sshd, tmp_path: Path) -> None:
    target = tmp_path / "target"
    cfg = tmp_path / "bad.toml"
    cfg.write_text(_device_toml(target, _free_port(), loop_hz=1000.0))
    before = sshd.accepted()
    r = _deploy(sshd, "--config", str(cfg), "--target-dir", str(target), "--init", "none",
                timeout=60.0)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "rates.loop_hz" in r.stderr and "1000" in r.stderr and "nothing was copied" in r.stderr
    assert "[2/6]" not in r.stdout  # no wheel built, no step after the config
    assert not target.exists()
    time.sleep(0.2)
    assert sshd.accepted() == before  # no SSH session at all


def test_deploy_dry_run_touches_nothing(sshd: Sshd, tmp_path: Path) -> None:
    target = tmp_path / "target"
    cfg = tmp_path / "device.toml"
    cfg.write_text(_device_toml(target, _free_port()))
    before = sshd.accepted()
    r = _deploy(sshd, "--config", str(cfg), "--target-dir", str(target), "--init", "none",
                "--dry-run", timeout=60.0)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "would run ssh" in r.stdout and "install.sh" in r.stdout
    assert f"VENV={target}/opt/pi-thimble/venv" in r.stdout
    assert not target.exists() and sshd.accepted() == before


def test_init_systemd_refused_where_systemd_does_not_run(sshd: Sshd, tmp_path: Path) -> None:
    """This machine has no running systemd: --init systemd stops after the probe, before any
    file is copied, and says what to use instead."""
    if Path("/run/systemd/system").is_dir():
        pytest.skip("systemd runs here: the refusal cannot be shown")
    target = tmp_path / "target"
    cfg = tmp_path / "device.toml"
    cfg.write_text(_device_toml(target, _free_port()))
    stages = set(Path("/tmp").glob("pi-thimble-deploy.*"))
    r = _deploy(sshd, "--config", str(cfg), "--target-dir", str(target), "--init", "systemd",
                timeout=120.0)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "systemd is not running there; use --init none" in r.stderr
    assert "[3/6]" in r.stdout and "[4/6]" not in r.stdout and not target.exists()
    assert set(Path("/tmp").glob("pi-thimble-deploy.*")) <= stages  # staging dir removed


@pytest.mark.parametrize("init", ["systemd", "none"])
def test_install_script_is_valid_sh(tmp_path: Path, init: str) -> None:
    """Both branches of the generated script parse (sh -n), also the systemd one that this
    machine cannot run."""
    from host.ops.deploy import DeployOptions, Layout, SshTarget, install_script

    opts = DeployOptions(target=SshTarget("127.0.0.1"), config=tmp_path / "x.toml",
                         layout=Layout(), init=init, extras=("spi", "i2c"))
    text = install_script(opts, "/tmp/stage dir", "pi_thimble-0.1.0-py3-none-any.whl", "ab" * 32,
                          [("thimble_host-0.1.0-py3-none-any.whl", "cd" * 32)], True,
                          ["deploy.md"])
    script = tmp_path / "install.sh"
    script.write_text(text)
    r = subprocess.run(["sh", "-n", str(script)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert "SPEC=/opt/pi-thimble/wheels/pi_thimble-0.1.0-py3-none-any.whl[spi,i2c]" in text \
        or "SPEC='/opt/pi-thimble/wheels/pi_thimble-0.1.0-py3-none-any.whl[spi,i2c]'" in text
    if init == "systemd":
        assert "systemctl restart" in text and "useradd --system" in text


def test_extras_endpoints_and_ssh_options() -> None:
    """The pure parts: extras from the config, where the alive check connects, ssh argv."""
    from pi_thimble import config

    from host.ops.deploy import DeployError, SshTarget, check_endpoints, extras_for

    pi = config.loads('[hardware]\nbackend = "pi"\n[hardware.adc]\nchip = "ads1115"\n'
                      '[hardware.servos]\ndriver = "lgpio"\n')
    assert extras_for(pi) == ("gpio", "i2c")
    assert extras_for(config.loads('[hardware]\nbackend = "emulated"\n')) == ()
    cfg = config.loads('[[links]]\ntype = "zenoh"\nsecurity = "none"\n'
                       'listen = ["tcp/0.0.0.0:7447", "tcp/127.0.0.1:7448"]\n'
                       'connect = ["tcp/192.168.1.10:7447"]\n'
                       '[[links]]\ntype = "serial"\nurl = "/dev/ttyUSB0"\n')
    assert extras_for(cfg) == ("serial",)
    assert check_endpoints(cfg, "thimble1") == (
        "tcp/thimble1:7447", "tcp/127.0.0.1:7448", "tcp/192.168.1.10:7447")
    t = SshTarget.parse("pi@thimble1", port=2222, identity="/k", ssh_config="/dev/null",
                        known_hosts="/kh", options=("StrictHostKeyChecking=yes",))
    argv = t.ssh_argv("true")
    assert argv[:3] == ["ssh", "-F", "/dev/null"] and argv[-3:] == ["pi@thimble1", "--", "true"]
    joined = " ".join(argv)
    assert "BatchMode=yes" in joined and "IdentitiesOnly=yes" in joined and "-p 2222" in joined
    assert "accept-new" not in joined and "StrictHostKeyChecking=yes" in joined
    assert t.scp_argv([Path("/a.whl")], "/tmp/s")[-2:] == ["/a.whl", "pi@thimble1:/tmp/s/"]
    assert SshTarget.parse("root@::1").scp_argv([Path("/a")], "/s")[-1] == "root@[::1]:/s/"
    for bad in ("", "-oProxyCommand=x", "a b"):
        with pytest.raises(DeployError):
            SshTarget.parse(bad)


def _rig_toml(target: Path, port: int) -> str:
    """Two thimbles in one service (one-Pi rig): ids 5 and 6 on one emulated MCP3008 and
    PCA9685, each with its own calibration file under the target's state folder."""
    state = target / "var/lib/pi-thimble"
    return f"""
[rates]
loop_hz = 100.0
[[links]]
type = "zenoh"
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
prefix = "{PREFIX}"
[hardware]
backend = "emulated"
[[thimbles]]
calibration_path = "{state / 'calibration-5.json'}"
[thimbles.device]
id = 5
name = "thumb"
[thimbles.hardware.adc]
channel = 0
[thimbles.hardware.servos]
channels = [0, 1, 2]
[[thimbles]]
calibration_path = "{state / 'calibration-6.json'}"
[thimbles.device]
id = 6
name = "index"
[thimbles.hardware.adc]
channel = 1
[thimbles.hardware.servos]
channels = [4, 5, 6]
"""


def test_deploy_two_thimbles_in_one_command(sshd: Sshd, tmp_path: Path) -> None:
    """`thimble-host deploy --config rig.toml`: one service for both thimbles, each with its
    own calibration file (installed, later kept), both alive on Zenoh, one process."""
    from pi_thimble.protocol import StateFlags

    target = tmp_path / "target"
    port = _free_port()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(_rig_toml(target, port))
    cals = {}
    for dev_id, serial in ((5, "THUMB-1"), (6, "INDEX-1")):
        cals[dev_id] = tmp_path / f"cal-{dev_id}.json"
        c = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "calibrate", "--hardware",
                            "emulated", "--non-interactive", "--samples", "10", "--serial",
                            serial, "--output", str(cals[dev_id])],
                           capture_output=True, text=True, timeout=120)
        assert c.returncode == 0, c.stdout + c.stderr
    config_marker = str(target / "etc/pi-thimble/thimble.toml")
    pidfile = target / "var/lib/pi-thimble/pi-thimble.pid"
    try:
        r = _deploy(sshd, "--config", str(cfg), "--target-dir", str(target), "--init", "none",
                    "--alive-timeout", "60", "--calibration", f"5={cals[5]}",
                    "--calibration", f"6={cals[6]}")
        assert r.returncode == 0, r.stdout + r.stderr
        out = r.stdout
        assert "2 thimbles in one service: 5 (thumb), 6 (index)" in out, out
        assert "alive: device 5 (thumb)" in out and "alive: device 6 (index)" in out, out
        state = target / "var/lib/pi-thimble"
        for dev_id in (5, 6):
            assert (state / f"calibration-{dev_id}.json").read_text() == \
                cals[dev_id].read_text()
            assert f"calibration {state / f'calibration-{dev_id}.json'}: installed" in out
        assert "check: 2 thimbles: OK" in out, out
        pid = int(pidfile.read_text())
        assert _processes(config_marker) == [pid]  # one process serves both
        from pi_thimble.links.zenoh_link import ZenohLink
        from pi_thimble.protocol import State

        got: dict[int, State] = {}
        links = [ZenohLink(_host_conf(port), prefix=PREFIX, role="host", device_id=dev_id,
                           on_message=lambda m: got.__setitem__(m.device_id, m)
                           if isinstance(m, State) else None) for dev_id in (5, 6)]
        try:
            deadline = time.monotonic() + 20.0
            while len(got) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            for link in links:
                link.close()
        assert sorted(got) == [5, 6]
        assert all(st.flags & StateFlags.CALIBRATED for st in got.values())  # own files
        # a re-run with another calibration never replaces the one on the target
        other = tmp_path / "other.json"
        other.write_text(cals[6].read_text().replace("INDEX-1", "INDEX-2"))
        r2 = _deploy(sshd, "--config", str(cfg), "--target-dir", str(target), "--init",
                     "none", "--alive-timeout", "60", "--calibration", f"6={other}")
        assert r2.returncode == 0, r2.stdout + r2.stderr
        assert "calibration-6.json: kept" in r2.stdout, r2.stdout
        assert "INDEX-1" in (state / "calibration-6.json").read_text()
    finally:
        if pidfile.exists():
            _stop(int(pidfile.read_text()))
        for pid in _processes(config_marker):
            _stop(pid)
    assert _processes(config_marker) == []


def _host_conf(port: int) -> object:
    from pi_thimble.zenoh_config import make_config

    return make_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
