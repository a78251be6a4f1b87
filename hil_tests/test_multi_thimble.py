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
from pi_thimble.protocol import Mode, ModeReason, Reject, State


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


def _status_when(tmp: Path, ok: Any, timeout: float = 5.0) -> tuple[dict, dict]:
    """The two emulated thimbles' status files (11, 12) once ``ok(s11, s12)``, or as they are
    at the deadline."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            got = tuple(json.loads((tmp / f"status-{i}.json").read_text()) for i in (11, 12))
        except (FileNotFoundError, ValueError):  # not written yet, or mid-write
            got = None
        if got is not None and (ok(*got) or time.monotonic() > deadline):
            return got  # type: ignore[return-value]
        assert time.monotonic() < deadline + 1.0, "no status files"
        time.sleep(0.05)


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
            # half a second of thimble 11's periods after 12's FAULT (its own clock)
            h1.wait_for(lambda s: s.t_device >= st2.t_device + 0.5, timeout=5.0)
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
            st_w = h2.wait_for(lambda s: s.mode in (Mode.SAFE, Mode.FAULT), timeout=5.0,
                               since=t_w)
            # 0.3 s of thimble 11's periods after that
            h1.wait_for(lambda s: s.t_device >= st_w.t_device + 0.3, timeout=5.0)
            assert all(st.mode == Mode.ACTIVE for t, st in h1.snapshot() if t >= t_w)
            # the emulated physics of each thimble behind the one shared PCA9685: 12's
            # platform back at rest while 11's still presses 3 mm with the pulses its States
            # report (the chip's 4.9 µs steps)
            s1, s2 = _status_when(tmp_path, lambda s1, s2: s2["d"] <= 1e-4)
            assert s2["d"] <= 1e-4, s2
            assert s1["d"] == pytest.approx(0.003, abs=1e-4), s1
            assert s1["pulses_us"] == pytest.approx(list(p1), abs=5.0), (s1, p1)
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
    the ratios with the absolute figures they are made of (no bound on the figures: a
    benchmark measures, tests check that what it prints is what it measured)."""
    r = subprocess.run([sys.executable, "-m", "pi_thimble.cli", "bench", "--hardware",
                        "emulated", "--thimbles", "2", "--seconds", "1", "--json"],
                       capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    one, two, floor = d["one"], d["two"], d["zenoh_floor"]
    # the ratios are those of the absolute figures printed beside them, and those are the
    # phases' own
    assert d["cpu_percent_service_one"] == one["cpu_percent_service"] > 0, d
    assert d["cpu_percent_service_two"] == two["cpu_percent_service"] > 0, d
    assert d["cpu_percent_zenoh_floor"] == floor["cpu_percent"] > 0, d
    assert d["cpu_ratio_two_to_one"] == pytest.approx(
        two["cpu_percent_service"] / one["cpu_percent_service"], abs=1e-3), d
    assert d["cpu_ratio_to_zenoh_floor"] == pytest.approx(
        two["cpu_percent_service"] / floor["cpu_percent"], abs=1e-3), d
    assert d["overruns"] == two["overruns"] >= 0
    assert d["period_jitter_ms_p99"] == two["period_jitter_ms_p99"]
    assert len(d["period_jitter_ms_p99"]) == 2 and all(j >= 0 for j in d["period_jitter_ms_p99"])
    # each phase ran its second at 100 Hz: one loop serves both thimbles (same periods)
    for ph in (one, two):
        assert ph["seconds"] >= 0.9 and all(p >= 0.5 * 100 * ph["seconds"] for p in ph["periods"])
    assert two["periods"][0] == two["periods"][1]
    assert all(n > 10 for n in two["commands_applied"])
    assert floor["links"] == 2 and floor["commands_received"] > 10


def test_sigterm_publishes_each_thimbles_released_state(tmp_path: Path) -> None:
    """As a single thimble does: on SIGTERM, SAFE/SHUTDOWN while ramping, then one last State
    per thimble with pulses 0 (its servos released)."""
    port = _free_port()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_toml(port, tmp_path))
    svc = spawn(cfg, tmp_path / "rig.log")
    hosts: list[Host] = []
    try:
        h1 = host_for(f"tcp/127.0.0.1:{port}", 11)
        hosts.append(h1)
        h2 = host_for("", 12, session=h1.session)
        hosts.append(h2)
        wait_states(hosts, svc)
        with h1.hold(d=0.002), h2.hold(d=0.002):
            for h in hosts:
                h.wait_for(lambda s: s.mode == Mode.ACTIVE, timeout=10.0)
            rc = svc.stop()
        time.sleep(0.3)  # the last States are in flight
        lasts = [h.latest() for h in hosts]
    finally:
        for h in hosts:
            h.link.close()
        svc.stop()
    assert rc == 0, svc.log()
    for h, last in zip(hosts, lasts, strict=True):
        shutdown = [s for _, s in h.snapshot() if s.reason == ModeReason.SHUTDOWN]
        assert shutdown, [s.reason.name for _, s in h.snapshot()[-5:]]
        assert last is not None and last.pulses_us == (0.0, 0.0, 0.0), last
        assert last.mode == Mode.SAFE and last.reason == ModeReason.SHUTDOWN


#: the flooding peer: its own process (so the test's GIL is not its), `rate` frames per second
#: on one key for `seconds`, then the count on stdout; frames of several kinds (see the test)
FLOOD = r"""
import struct, sys, time, zenoh
from pi_thimble.zenoh_config import make_config
ep, prefix, dev, kind, rate, seconds = sys.argv[1:7]
dev, rate, seconds = int(dev), float(rate), float(seconds)
s = zenoh.open(make_config(mode="peer", connect=[ep]))
key = f"{prefix}/thimble/{dev}"
epoch = [0]
def on_state(sample):
    b = sample.payload.to_bytes()
    if len(b) == 126:
        epoch[0] = struct.unpack_from("<I", b, 122)[0]
sub = s.declare_subscriber(f"{key}/state", on_state)
while not epoch[0]:
    time.sleep(0.01)
pub = s.declare_publisher(f"{key}/cmd")
HDR, CMD = struct.Struct("<2sBBH"), struct.Struct("<HBBIdfffffI")
def cmd(seq, t, ep_):
    return HDR.pack(b"PT", 2, 1, 40) + CMD.pack(dev, 0, 0, seq % 2**32, t, 0.1, 0.0, 0.003,
                                                 0.5, 0.0, ep_)
kinds = {
    "rejected": lambda k, t: (cmd(k, t - 1500.0, epoch[0] ^ 1) if k % 3 == 0 else
                              b"PT\x02\x01" + bytes(40) if k % 3 == 1 else
                              cmd(k, t - 30.0, epoch[0])),
    "valid": lambda k, t: cmd(1_000_000 + k * 7919, t, epoch[0]),
}
make = kinds[kind]
n = 0
t0 = time.monotonic()
while True:
    now = time.monotonic()
    if now - t0 >= seconds:
        break
    due = int((now - t0) * rate)
    while n < due:
        pub.put(make(n, time.monotonic()))
        n += 1
    time.sleep(0.0005)
print(n, flush=True)
s.close()
"""


@pytest.mark.realtime
@pytest.mark.parametrize("kind", ["rejected", "valid"])
def test_a_flood_on_one_thimble_leaves_the_other_alone(tmp_path: Path, kind: str,
                                                       record_property: Any) -> None:
    """5,000 frames/s on thimble 11's command key for 3 s, from another process: frames the
    device refuses (another epoch, garbage, stale) or commands it must take (fresh series
    with the epoch, as any peer on plain TCP can send). Thimble 12's States, by the device's
    own timestamps: their rate within ±2 % of 100 Hz and no gap over 15 ms (beyond what the
    same run shows without the flood)."""
    port = _free_port()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig_toml(port, tmp_path))
    svc = spawn(cfg, tmp_path / "rig.log")
    hosts: list[Host] = []
    flood: subprocess.Popen[str] | None = None
    try:
        h1 = host_for(f"tcp/127.0.0.1:{port}", 11)
        hosts.append(h1)
        h2 = host_for("", 12, session=h1.session)
        hosts.append(h2)
        wait_states(hosts, svc)
        # the host commands both, a light press (below either finger's force cap)
        with h1.hold(d=0.0005), h2.hold(d=0.0005):
            h1.wait_for(lambda s: s.mode == Mode.ACTIVE, timeout=10.0)
            h2.wait_for(lambda s: s.mode == Mode.ACTIVE, timeout=10.0)
            b0 = time.monotonic()
            time.sleep(2.0)  # the same window without the flood: what this machine gives now
            b1 = time.monotonic()
            flood = subprocess.Popen(
                [sys.executable, "-c", FLOOD, f"tcp/127.0.0.1:{port}", PREFIX, "11", kind,
                 "5000", "3.0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            # the flood has begun when thimble 11 counts its frames (or applies them)
            t_wait = time.monotonic()
            h1.wait_for(lambda s: sum(s.rejected) > 100 or abs(s.d - 0.003) < 1e-6,
                        timeout=20.0, since=t_wait)
            t0 = time.monotonic()
            time.sleep(2.0)
            t1 = time.monotonic()
            out, err = flood.communicate(timeout=30.0)
        sent = int(out.split()[-1]) if out.split() else 0
    finally:
        if flood is not None and flood.poll() is None:
            flood.kill()
            flood.wait(5.0)
        for h in hosts:
            h.link.close()
        rc = svc.stop()
    def figures_of(a: float, b: float) -> tuple[list[State], float, float]:
        sts = [s for t, s in h2.snapshot() if a <= t <= b]
        ts = [s.t_device for s in sts]
        gaps = [y - x for x, y in zip(ts, ts[1:], strict=False)]
        return sts, (len(ts) - 1) / (ts[-1] - ts[0]), max(gaps)

    sts, rate, gap = figures_of(t0, t1)
    _, rate_base, gap_base = figures_of(b0, b1)
    s11 = [s for t, s in h1.snapshot() if t0 <= t <= t1]
    figures = {"kind": kind, "flood_sent": sent, "flood_rate_hz": round(sent / 3.0),
               "neighbour_states": len(sts), "neighbour_rate_hz": round(rate, 2),
               "neighbour_max_gap_ms": round(1000 * gap, 2),
               "baseline_rate_hz": round(rate_base, 2),
               "baseline_max_gap_ms": round(1000 * gap_base, 2),
               "neighbour_not_active": sum(s.mode != Mode.ACTIVE for s in sts),
               "neighbour_modes": sorted({f"{s.mode.name}/{s.reason.name}" for s in sts}),
               "flooded_rejected": {r.name: s11[-1].rejected[r] - s11[0].rejected[r]
                                    for r in Reject if s11[-1].rejected[r] != s11[0].rejected[r]},
               "overruns": sts[-1].overruns - sts[0].overruns}
    print("flood on a neighbour:", figures)
    record_property("flood", figures)
    assert rc == 0, svc.log()
    assert sent >= 0.9 * 5000 * 3.0, (figures, err[-2000:])
    # ±2 % of 100 Hz and no gap over 15 ms. On this shared 2-core machine a loaded moment
    # slows the loop by itself (the baseline window, without the flood, shows how much): then
    # the flood may cost no more than 2 % of the rate, and 5 ms of gap, beyond what it did
    assert rate >= min(98.0, rate_base - 2.0) and rate <= 102.0, figures
    assert gap <= max(0.015, gap_base + 0.005), figures
    assert figures["neighbour_not_active"] == 0, figures
