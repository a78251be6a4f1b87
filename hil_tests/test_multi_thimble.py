"""One Pi, two thimbles: the multi-thimble service in its own process over one emulated ADC and
one emulated PCA9685, driven by a real Zenoh host peer; two single-thimble processes on one
shared (file-backed) emulated PCA9685; duplicate ids refused. Loopback only, scouting off;
every process is stopped by its own handle in a ``finally``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pi_thimble.protocol import Mode, ModeReason, Reject


def _conftest() -> Any:
    """hil_tests/conftest.py as pytest loaded it (importlib mode: no package import)."""
    here = Path(__file__).resolve().parent / "conftest.py"
    for mod in list(sys.modules.values()):
        if getattr(mod, "__file__", None) and Path(mod.__file__).resolve() == here:
            return mod
    raise AssertionError("hil_tests/conftest.py not loaded")


C = _conftest()
PREFIX, Host, Service, _free_port = C.PREFIX, C.Host, C.Service, C._free_port

pytestmark = pytest.mark.timeout(180)


def rig_toml(port: int, tmp: Path, ids: tuple[int, int] = (11, 12), *, connect: str = "",
             watchdog_s: float = 1.0) -> str:
    """A two-thimble emulated rig. The watchdog is generous (1 s, the most allowed): these
    tests are about isolation, and on a loaded test machine the test's own command threads
    were seen to stall for over 200 ms (both thimbles' watchdogs tripping together)."""
    def th(i: int, tid: int, adc: int, chans: str) -> str:
        return f"""
[[thimbles]]
calibration_path = "{tmp / f'cal-{tid}.json'}"
[thimbles.device]
id = {tid}
name = "t{tid}"
[thimbles.hardware.adc]
channel = {adc}
[thimbles.hardware.servos]
channels = {chans}
[thimbles.hardware.emulator]
seed = {tid}
faults_file = "{tmp / f'faults-{tid}.json'}"
status_file = "{tmp / f'status-{tid}.json'}"
"""
    con = json.dumps([connect] if connect else [])
    return f"""
[rates]
loop_hz = 100.0
[safety]
watchdog_s = {watchdog_s}
safe_ramp_s = 0.04
retry_backoff_s = [0.05, 0.1, 0.2]
[[links]]
type = "zenoh"
listen = ["tcp/127.0.0.1:{port}"]
connect = {con}
prefix = "{PREFIX}"
[hardware]
backend = "emulated"
[limits]
force_cap_n = 1.8
""" + th(0, ids[0], 0, "[0, 1, 2]") + th(1, ids[1], 1, "[4, 5, 6]")


def spawn(cfg: Path, log_path: Path, env: dict[str, str] | None = None) -> Service:
    e = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    with open(log_path, "ab") as logf:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pi_thimble.cli", "run", "--config", str(cfg)],
            stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=e)
    return Service(proc, "", cfg.parent, 0, log_path)


def host_for(endpoint: str, device_id: int, session: Any = None) -> Host:
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    h = Host(link=None, session=None, device_id=device_id)
    src = session if session is not None else make_config(mode="peer", connect=[endpoint])
    link = ZenohLink(src, prefix=PREFIX, role="host", device_id=device_id,
                     on_message=h.on_message)
    h.link, h.session = link, link.session
    return h


def wait_states(hosts: list[Host], svc: Service, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while any(h.latest() is None for h in hosts):
        if not svc.alive():
            raise AssertionError(f"service exited ({svc.proc.returncode}):\n{svc.log()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no State from every thimble within {timeout} s:\n{svc.log()}")
        time.sleep(0.02)


def test_one_process_serves_two_thimbles_each_isolated(tmp_path: Path) -> None:
    from pi_thimble.emulator.device import write_faults

    port = _free_port()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_toml(port, tmp_path))
    svc = spawn(cfg, tmp_path / "rig.log")
    hosts: list[Host] = []
    try:
        h1 = host_for(f"tcp/127.0.0.1:{port}", 11)
        hosts.append(h1)
        h2 = host_for("", 12, session=h1.session)  # one host session, two thimbles
        hosts.append(h2)
        wait_states(hosts, svc)
        assert h1.latest().device_id == 11 and h2.latest().device_id == 12
        # one process, one Zenoh session: both thimbles' State streams at 100 Hz each
        t0 = time.monotonic()
        time.sleep(1.0)
        for h in hosts:
            sts = [st for t, st in h.snapshot() if t >= t0]
            dts = sorted(b.t_device - a.t_device for a, b in zip(sts, sts[1:], strict=False))
            assert len(sts) > 20 and dts[len(dts) // 2] == pytest.approx(0.01, abs=0.003), \
                (len(sts), dts[len(dts) // 2])  # the median period: robust to a loaded machine
        with h1.hold(d=0.003), h2.hold(d=0.003) as c2:
            # both pressing, and thimble 11 arrived (its rate-limited approach is over: from
            # here on its pulses stay what they are unless something moves it)
            h1.wait_for(lambda s: s.mode == Mode.ACTIVE and s.force > 0.5
                        and abs(s.d - 0.003) < 1e-5, timeout=10.0)
            h2.wait_for(lambda s: s.mode == Mode.ACTIVE and s.force > 0.5, timeout=10.0)
            time.sleep(0.1)
            p1 = h1.latest().pulses_us
            # thimble 12: a malformed frame, then its FSR lead opens while it presses → FAULT
            h2.put_raw(b"\x00" * 12)
            write_faults(tmp_path / "faults-12.json", fsr_open=True)
            t_f = time.monotonic()
            st2 = h2.wait_for(lambda s: s.mode == Mode.FAULT, timeout=5.0, since=t_f)
            assert st2.reason == ModeReason.ADC_OPEN_CIRCUIT
            assert st2.rejected[int(Reject.BAD_MAGIC)] + st2.rejected[int(Reject.BAD_LENGTH)] \
                >= 1
            time.sleep(0.5)
            # thimble 11 never moved: ACTIVE all along, same pulses, nothing rejected
            after = [st for t, st in h1.snapshot() if t >= t_f]
            assert after and all(st.mode == Mode.ACTIVE for st in after), \
                sorted({(st.mode.name, st.reason.name, st.watchdog_trips) for st in after})
            assert all(st.pulses_us == pytest.approx(p1, abs=0.01) for st in after)
            assert sum(h1.latest().rejected) == 0
            # thimble 12's commands stop: its watchdog; 11 still ACTIVE
            write_faults(tmp_path / "faults-12.json")
            c2.stop()
            t_w = time.monotonic()
            h2.wait_for(lambda s: s.mode in (Mode.SAFE, Mode.FAULT), timeout=5.0, since=t_w)
            time.sleep(0.3)
            assert all(st.mode == Mode.ACTIVE for t, st in h1.snapshot() if t >= t_w)
        # the emulated physics of each thimble behind the one shared PCA9685
        s1 = json.loads((tmp_path / "status-11.json").read_text())
        s2 = json.loads((tmp_path / "status-12.json").read_text())
        assert s1["pulses_us"] != s2["pulses_us"] or s1["d"] != s2["d"]
    finally:
        for h in hosts[:1]:
            h.link.close()
        for h in hosts[1:]:
            h.link.close()
        rc = svc.stop()
    assert rc == 0, svc.log()
    log = svc.log()
    assert "2 thimbles 11 (t11), 12 (t12)" in log
    assert "thimble 11 stopped after" in log and "thimble 12 stopped after" in log


def test_second_single_service_leaves_the_first_pulses_alone(tmp_path: Path) -> None:
    """Two single-thimble processes on one (file-backed) emulated PCA9685: unsupported, warned,
    and the second start-up does not disturb the first thimble's pulses."""
    service_toml = C.service_toml
    from pi_thimble.emulator.chips import FileBackedPCA9685

    chip = tmp_path / "pca9685.bin"
    env = {"PI_THIMBLE_EMULATOR_SHARED_PCA9685": str(chip)}
    services: list[Service] = []
    hosts: list[Host] = []
    try:
        pa, pb = _free_port(), _free_port()
        (tmp_path / "a").mkdir()
        (tmp_path / "b").mkdir()
        ca, cb = tmp_path / "a" / "device.toml", tmp_path / "b" / "device.toml"
        # a 1 s watchdog: a loaded machine must not turn a stalled test thread into a moving
        # platform (the test is about the chip's start-up, not about timing)
        ca.write_text(service_toml(pa, tmp_path / "a", device_id=21, watchdog_s=1.0))
        cb.write_text(service_toml(pb, tmp_path / "b", device_id=22, watchdog_s=1.0, extra="""
[hardware.servos]
channels = [4, 5, 6]
""".replace("[limits]", "")))
        a = spawn(ca, tmp_path / "a.log", env)
        services.append(a)
        h = host_for(f"tcp/127.0.0.1:{pa}", 21)
        hosts.append(h)
        wait_states([h], a)
        reader = FileBackedPCA9685(chip)
        try:
            with h.hold(alpha=0.1, d=0.002):
                h.wait_for(lambda s: s.mode == Mode.ACTIVE and abs(s.d - 0.002) < 1e-6, 10.0)
                time.sleep(0.3)
                before = [reader.pulses_us(c) for c in (0, 1, 2)]
                assert all(p is not None for p in before)
                b = spawn(cb, tmp_path / "b.log", env)
                services.append(b)
                seen: list[list[float | None]] = []
                t_end = time.monotonic() + 30.0
                while time.monotonic() < t_end and "links" not in b.log():
                    seen.append([reader.pulses_us(c) for c in (0, 1, 2)])
                    assert b.alive(), b.log()
                for _ in range(200):  # and a while after its start-up
                    seen.append([reader.pulses_us(c) for c in (0, 1, 2)])
                    time.sleep(0.002)
                assert "links" in b.log(), b.log()
                assert len(seen) > 200
                assert all(s == before for s in seen), [s for s in seen if s != before][:3]
                assert all(st.mode == Mode.ACTIVE for t, st in h.snapshot()[-50:])
                assert reader.prescale == 121
        finally:
            reader.close()
        assert "unsupported" in b.log() and "[0, 1, 2]" in b.log()
    finally:
        for hh in hosts:
            hh.link.close()
        for s in services:
            s.stop()


def test_duplicate_id_refused(tmp_path: Path) -> None:
    """Two services with the same id on one prefix: neither goes ACTIVE; both log the clash."""
    service_toml = C.service_toml

    pa, pb = _free_port(), _free_port()
    services: list[Service] = []
    hosts: list[Host] = []
    try:
        for name, port, connect in (("a", pa, ()), ("b", pb, (f"tcp/127.0.0.1:{pa}",))):
            d = tmp_path / name
            d.mkdir()
            (d / "device.toml").write_text(service_toml(port, d, device_id=31, connect=connect))
            services.append(spawn(d / "device.toml", tmp_path / f"{name}.log"))
        h = host_for(f"tcp/127.0.0.1:{pa}", 31)
        hosts.append(h)
        for s in services:
            wait_states([h], s)
        deadline = time.monotonic() + 20.0
        while not all("also served by" in s.log() for s in services):
            assert time.monotonic() < deadline, [s.log() for s in services]
            time.sleep(0.05)
        # `thimble-host devices` reports the clash by name instead of merging the two
        dev = subprocess.run(
            [sys.executable, "-m", "host.cli.main", "devices", "--seconds", "1.5",
             "--prefix", PREFIX, "--connect", f"tcp/127.0.0.1:{pa}"],
            capture_output=True, text=True, timeout=60)
        assert dev.returncode == 0, dev.stderr
        assert "CLASH: thimble 31 (hil): 2 services claim this id" in dev.stdout, dev.stdout
        with h.hold(d=0.002):
            time.sleep(1.0)
            sts = [st for _, st in h.snapshot()[-50:]]
        assert sts and all(st.mode != Mode.ACTIVE for st in sts)
        assert max(st.rejected[int(Reject.WRONG_DEVICE)] for st in sts) > 10
        # the second one goes away: the first accepts commands again
        services[1].stop()
        with h.hold(d=0.002):
            h.wait_for(lambda s: s.mode == Mode.ACTIVE, timeout=10.0)
    finally:
        for hh in hosts:
            hh.link.close()
        for s in services:
            s.stop()


def test_bench_two_thimbles_prints_the_figures() -> None:
    """`pi-thimble bench --thimbles 2 --json` runs its three phases (floor, one, two) and prints
    the ratios with the absolute figures (figures only: no bound on them here)."""
    r = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "bench", "--hardware",
                        "emulated", "--thimbles", "2", "--seconds", "1", "--json"],
                       capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("cpu_ratio_two_to_one", "cpu_ratio_to_zenoh_floor", "overruns",
              "period_jitter_ms_p99", "cpu_percent_service_one", "cpu_percent_service_two",
              "cpu_percent_zenoh_floor"):
        assert k in d, d
    assert len(d["period_jitter_ms_p99"]) == 2
    two = d["two"]
    assert two["periods"][0] == two["periods"][1] > 50  # one loop serves both
    assert all(n > 10 for n in two["commands_applied"])
    assert d["zenoh_floor"]["links"] == 2 and d["zenoh_floor"]["commands_received"] > 10
