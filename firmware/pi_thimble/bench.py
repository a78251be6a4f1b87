"""`pi-thimble bench`: the real device loop over the emulator, measured.

The service runs in this process exactly as ``pi-thimble run`` runs it (same DeviceService,
same drivers over the chip emulators, a real Zenoh peer session listening on a free loopback
port). A second process (``python -m pi_thimble.bench --peer``) connects to it and sends
commands at the loop rate, so its CPU is not counted. Figures:

- ``period_jitter_us_p50`` / ``_p99``: how late each period started after its absolute
  deadline [µs];
- ``overruns``: periods missed entirely;
- ``cpu_percent``: user + system CPU time of this whole process over the run / wall time [% of
  one core] (loop, emulator, Zenoh threads);
- ``emulator_physics_cpu_percent``: the part of it spent in the emulator's physics (servo
  model, forward kinematics, FSR), which stands in for the hardware and does not run on a Pi;
- ``cpu_percent_service``: ``cpu_percent`` minus the physics — the service's own cost (its
  code, the drivers, the chip emulators' byte handling in place of bus transfers, Zenoh), the
  figure the CPU goal applies to; split into ``loop_thread_cpu_percent_service`` (the loop
  thread without the physics, which runs inside its ADC reads) and
  ``other_threads_cpu_percent`` (Zenoh's threads, on which commands are also applied).

``python -m pi_thimble.bench --zenoh-floor [--seconds S] [--rate HZ]`` measures the floor under
that: the same Zenoh link and peer, a callback that only counts the commands, and one State
published per period — no device loop, no hardware.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time
from array import array
from typing import TYPE_CHECKING, Any, Literal

from pi_thimble import config as config_mod
from pi_thimble.config import Config, ZenohLinkConfig
from pi_thimble.hardware import Hardware, open_hardware
from pi_thimble.links.base import Link
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.net import free_port
from pi_thimble.protocol import Command, Mode, ModeReason, State
from pi_thimble.service_setup import open_links
from pi_thimble.zenoh_config import make_config

if TYPE_CHECKING:
    from pi_thimble.device import DeviceService, LoopStats


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    s = sorted(xs)
    k = min(len(s) - 1, max(0, int(math.ceil(q / 100.0 * len(s))) - 1))
    return s[k]


def run_bench(config_path: str | None = None,
              hardware: Literal["pi", "emulated"] | None = "emulated",
              seconds: float = 10.0, rate_hz: float = 100.0,
              realtime_priority: int | None = None) -> dict[str, Any]:
    """Run the loop for ``seconds`` with a command peer; return the figures."""
    # the device service loads numpy and the CLI imports this module:
    # deferred so that --help stays light
    from pi_thimble.device import DeviceService

    cfg, endpoint = _bench_config(config_path, hardware, rate_hz, realtime_priority)
    hw = open_hardware(cfg)
    links: list[Link] = []
    peer: subprocess.Popen[str] | None = None
    try:
        service = DeviceService(cfg, hw)
        links = open_links(cfg, None, service)
        peer = _start_peer(endpoint, cfg.device.id, rate_hz, seconds)
        base = _warm_up(service)
        window = _measure(service, hw, seconds)
    finally:
        for link in links:
            link.close()
        hw.close()
        peer_out = _stop_peer(peer)
    return _figures(cfg, rate_hz, service, base, window, peer_out)


def _bench_config(config_path: str | None, hardware: Literal["pi", "emulated"] | None,
                  rate_hz: float, realtime_priority: int | None) -> tuple[Config, str]:
    """The config at ``config_path`` with the bench's rate, backend and one Zenoh link
    listening on a free loopback port; and that endpoint."""
    cfg = config_mod.load(config_path)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = dataclasses.replace(
        cfg,
        rates=dataclasses.replace(
            cfg.rates, loop_hz=float(rate_hz),
            realtime_priority=(cfg.rates.realtime_priority if realtime_priority is None
                               else int(realtime_priority))),
        hardware=dataclasses.replace(cfg.hardware, backend=hardware or "emulated"),
        links=(ZenohLinkConfig(listen=(endpoint,), prefix="bench"),),
    )
    return cfg, endpoint


def _start_peer(endpoint: str, device_id: int, rate_hz: float,
                seconds: float) -> subprocess.Popen[str]:
    """The command peer process (:func:`peer_main`), a little longer than the run."""
    return subprocess.Popen(
        [sys.executable, "-m", "pi_thimble.bench", "--peer", "--connect", endpoint,
         "--device-id", str(device_id), "--rate", str(rate_hz),
         "--seconds", str(seconds + 3.0), "--prefix", "bench"],
        stdout=subprocess.PIPE, text=True)


def _warm_up(service: DeviceService) -> LoopStats:
    """Run until the peer's commands arrive, then half a second more; the counters at the
    start of the clean window (the jitter samples start afresh)."""
    t_wait = time.monotonic() + 20.0
    while service.stats().commands_applied == 0 and time.monotonic() < t_wait:
        service.run(duration=0.5, shutdown=False)
    service.run(duration=0.5, shutdown=False)
    base = service.stats()
    service.jitter_s = array("d")
    return base


@dataclasses.dataclass(frozen=True)
class _Window:
    """What the measured window cost [s of CPU or wall] and the counters at its end."""

    cpu_s: float  # user + system, the whole process
    physics_s: float  # the emulator's physics (not on a Pi)
    wall_s: float
    loop_thread_s: float  # the loop thread (this one)
    stats: LoopStats


def _measure(service: DeviceService, hw: Hardware, seconds: float) -> _Window:
    """Run the loop for ``seconds`` on this thread, timing the process, the loop thread and
    the emulator's physics."""
    emu = hw.emulator
    e0 = emu.physics_cpu_s if emu is not None else 0.0
    c0 = os.times()
    w0 = time.monotonic()
    l0 = time.thread_time()
    service.run(duration=seconds, shutdown=False)  # the loop runs on this thread
    l1 = time.thread_time()
    w1 = time.monotonic()
    c1 = os.times()
    e1 = emu.physics_cpu_s if emu is not None else 0.0
    st = service.stats()
    return _Window(cpu_s=(c1.user - c0.user) + (c1.system - c0.system), physics_s=e1 - e0,
                   wall_s=w1 - w0, loop_thread_s=l1 - l0, stats=st)


def _stop_peer(peer: subprocess.Popen[str] | None) -> dict[str, Any]:
    """Stop the peer; the counts it printed ({} if none)."""
    peer_out: dict[str, Any] = {}
    if peer is not None:
        peer.terminate()
        try:
            out, _ = peer.communicate(timeout=5.0)
            peer_out = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        except (subprocess.TimeoutExpired, ValueError, IndexError):
            peer.kill()
            peer.communicate()
    return peer_out


def _figures(cfg: Config, rate_hz: float, service: DeviceService, base: LoopStats, w: _Window,
             peer_out: dict[str, Any]) -> dict[str, Any]:
    """The bench's figures (module doc) from the window and the counters before and after."""
    jit = [x * 1e6 for x in service.jitter_s]
    cpu, phys, wall, st = w.cpu_s, w.physics_s, w.wall_s, w.stats
    return {
        "rate_hz": rate_hz,
        "seconds": round(wall, 3),
        "periods": st.periods - base.periods,
        "period_jitter_us_p50": round(percentile(jit, 50), 1),
        "period_jitter_us_p99": round(percentile(jit, 99), 1),
        "period_jitter_us_max": round(max(jit), 1) if jit else math.nan,
        "overruns": st.overruns - base.overruns,
        "cpu_percent": round(100.0 * cpu / wall, 2),  # whole process
        "emulator_physics_cpu_percent": round(100.0 * phys / wall, 2),  # not on a Pi
        "cpu_percent_service": round(100.0 * (cpu - phys) / wall, 2),  # the CPU goal's figure
        # where the service's share goes: the loop thread (without the physics, which runs
        # inside its ADC reads) and the rest (Zenoh's threads, which also apply the commands)
        "loop_thread_cpu_percent_service": round(100.0 * (w.loop_thread_s - phys) / wall, 2),
        "other_threads_cpu_percent": round(100.0 * (cpu - w.loop_thread_s) / wall, 2),
        "realtime_priority": cfg.rates.realtime_priority,
        "commands_applied": st.commands_applied - base.commands_applied,
        "commands_rejected": sum(st.rejected) - sum(base.rejected),
        "watchdog_trips": st.watchdog_trips - base.watchdog_trips,
        "peer_commands_sent": peer_out.get("sent"),
        "peer_states_received": peer_out.get("states"),
        "hardware": cfg.hardware.backend,
        "adc": cfg.hardware.adc.chip, "servos": cfg.hardware.servos.driver,
        "pid": os.getpid(),
    }


def run_zenoh_floor(seconds: float = 10.0, rate_hz: float = 100.0) -> dict[str, Any]:
    """CPU of a device-role ZenohLink alone: the bench's peer sends commands at ``rate_hz``,
    the callback only counts them, and a fixed State is published every period [% of a core]."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = [0]

    def on_command(_msg: object) -> None:
        got[0] += 1

    with ZenohLink(make_config(mode="peer", listen=[endpoint]), prefix="bench", role="device",
                   device_id=1, on_message=on_command) as link:
        peer = subprocess.Popen(
            [sys.executable, "-m", "pi_thimble.bench", "--peer", "--connect", endpoint,
             "--device-id", "1", "--rate", str(rate_hz), "--seconds", str(seconds + 25.0),
             "--prefix", "bench"], stdout=subprocess.DEVNULL)
        try:
            t_wait = time.monotonic() + 20.0
            while got[0] == 0 and time.monotonic() < t_wait:
                time.sleep(0.05)
            time.sleep(0.5)
            period, seq = 1.0 / rate_hz, 0
            n0, c0, w0, l0 = got[0], os.times(), time.monotonic(), time.thread_time()
            t_next = w0
            while time.monotonic() - w0 < seconds:
                link.send(State(device_id=1, seq=seq, t_device=time.monotonic(), force=0.0,
                                adc_raw=0, alpha=0.0, beta=0.0, d=0.0,
                                pulses_us=(1500.0, 1500.0, 1500.0), mode=Mode.ACTIVE,
                                reason=ModeReason.NONE))
                seq += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            l1, w1, c1 = time.thread_time(), time.monotonic(), os.times()
        finally:
            peer.terminate()
            try:
                peer.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                peer.kill()
                peer.wait()
    wall = w1 - w0
    cpu = (c1.user - c0.user) + (c1.system - c0.system)
    return {"rate_hz": rate_hz, "seconds": round(wall, 3), "states_sent": seq,
            "commands_received": got[0] - n0, "cpu_percent": round(100.0 * cpu / wall, 2),
            "publisher_thread_cpu_percent": round(100.0 * (l1 - l0) / wall, 2),
            "other_threads_cpu_percent": round(100.0 * (cpu - (l1 - l0)) / wall, 2)}


def peer_main(argv: list[str]) -> int:
    """The command peer: sends a slow press-and-tilt pattern at ``--rate``; prints counts."""
    import signal

    p = argparse.ArgumentParser(prog="pi_thimble.bench --peer")
    p.add_argument("--peer", action="store_true")
    p.add_argument("--connect", required=True)
    p.add_argument("--device-id", type=int, default=1)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--prefix", default="pt")
    a = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    states = 0

    def on_state(msg: object) -> None:
        nonlocal states
        if isinstance(msg, State):
            states += 1

    conf = make_config(mode="peer", connect=[a.connect])
    sent = 0
    with ZenohLink(conf, prefix=a.prefix, role="host", device_id=a.device_id,
                   on_message=on_state) as link:
        period = 1.0 / a.rate
        t0 = time.monotonic()
        t_next = t0
        while not stop.is_set() and time.monotonic() - t0 < a.seconds:
            t = time.monotonic()
            ph = 2.0 * math.pi * 0.5 * (t - t0)
            link.send(Command(device_id=a.device_id, seq=sent, t_host=t,
                              alpha=0.2 * math.sin(ph), beta=0.2 * math.cos(ph),
                              d=0.002 + 0.0015 * math.sin(ph), ttl=0.2,
                              epoch=link.epoch))
            sent += 1
            t_next += period
            stop.wait(max(0.0, t_next - time.monotonic()))
    print(json.dumps({"sent": sent, "states": states}), flush=True)
    return 0


if __name__ == "__main__":
    if "--peer" in sys.argv[1:]:
        sys.exit(peer_main(sys.argv[1:]))
    if "--zenoh-floor" in sys.argv[1:]:
        fp = argparse.ArgumentParser(prog="pi_thimble.bench --zenoh-floor")
        fp.add_argument("--zenoh-floor", action="store_true")
        fp.add_argument("--seconds", type=float, default=10.0)
        fp.add_argument("--rate", type=float, default=100.0)
        fa = fp.parse_args(sys.argv[1:])
        print(json.dumps(run_zenoh_floor(fa.seconds, fa.rate)))
        sys.exit(0)
    print("usage: pi-thimble bench, or python -m pi_thimble.bench --zenoh-floor "
          "[--seconds S] [--rate HZ] (--peer is internal)", file=sys.stderr)
    sys.exit(2)
