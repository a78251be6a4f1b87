"""`pi-thimble bench --thimbles N`: the multi-thimble service measured against itself and Zenoh.

In one run, in this process, one phase after the other (each with a fresh Zenoh session
listening on a free loopback port and one command peer process per thimble, ``python -m
pi_thimble.bench --peer``, whose CPU is not counted):

1. ``zenoh_floor``: the same links and peers with no device loop — N device-role links on one
   session, callbacks that only count the commands, one fixed State per link per period;
2. ``one``: the multi-thimble service (:class:`pi_thimble.multi.MultiService`) serving one
   thimble over the emulated shared chips;
3. ``two`` (N thimbles): the same service serving N thimbles on one emulated ADC and servo
   board.

CPU figures are user + system time of the whole process over the window [% of one core]; for
the service phases the emulator (the emulated chips behind the SPI and I2C transfers and the
physics they sample, which a Pi does not run: it has the real chips) is subtracted
(``cpu_percent_service``; ``cpu_percent_service_with_chips`` subtracts the physics alone, as
this benchmark did before, and its ratios are printed too). Printed: ``cpu_ratio_two_to_one``
(N thimbles against one; aim ≤ 1.3), ``cpu_ratio_to_zenoh_floor`` (N thimbles against the
N-link floor; aim ≤ 2), ``overruns`` (N-thimble phase) and each thimble's period jitter p99
[ms], with the absolute figures beside them.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from array import array
from typing import Any

from pi_thimble import rig as rig_mod
from pi_thimble.bench import free_port, percentile
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Mode, ModeReason, State
from pi_thimble.zenoh_config import make_config
from pi_thimble.zenoh_session import open_session


def _rig_doc(n: int, endpoint: str, rate_hz: float, realtime_priority: int) -> dict[str, Any]:
    return {
        "rates": {"loop_hz": float(rate_hz), "realtime_priority": int(realtime_priority)},
        "links": [{"type": "zenoh", "listen": [endpoint], "prefix": "bench",
                   "security": "none"}],
        "hardware": {"backend": "emulated"},
        "thimbles": [{"device": {"id": i + 1, "name": f"bench{i + 1}"},
                      "calibration_path": f"/nonexistent/pi-thimble-bench-{i + 1}.json",
                      "hardware": {"adc": {"channel": i},
                                   "servos": {"channels": [4 * i, 4 * i + 1, 4 * i + 2]},
                                   "emulator": {"seed": i}}}
                     for i in range(n)],
    }


def _peers(endpoint: str, ids: list[int], rate_hz: float, seconds: float
           ) -> list[subprocess.Popen[str]]:
    return [subprocess.Popen(
        [sys.executable, "-m", "pi_thimble.bench", "--peer", "--connect", endpoint,
         "--device-id", str(i), "--rate", str(rate_hz), "--seconds", str(seconds),
         "--prefix", "bench"], stdout=subprocess.PIPE, text=True) for i in ids]


def _stop(peers: list[subprocess.Popen[str]]) -> list[dict[str, Any]]:
    out = []
    for p in peers:
        p.terminate()
        try:
            text, _ = p.communicate(timeout=5.0)
            out.append(json.loads(text.strip().splitlines()[-1]) if text.strip() else {})
        except (subprocess.TimeoutExpired, ValueError, IndexError):
            p.kill()
            p.communicate()
            out.append({})
    return out


def _floor(n: int, seconds: float, rate_hz: float) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = [0] * n
    with open_session(make_config(mode="peer", listen=[endpoint])) as session:
        links = []
        peers: list[subprocess.Popen[str]] = []
        try:
            for i in range(n):
                def on_command(_msg: object, i: int = i) -> None:
                    got[i] += 1

                links.append(ZenohLink(session, prefix="bench", role="device", device_id=i + 1,
                                       on_message=on_command))
            peers = _peers(endpoint, [i + 1 for i in range(n)], rate_hz, seconds + 25.0)
            t_wait = time.monotonic() + 20.0
            while min(got) == 0 and time.monotonic() < t_wait:
                time.sleep(0.05)
            time.sleep(0.5)
            period, seq = 1.0 / rate_hz, 0
            n0, c0, w0 = sum(got), os.times(), time.monotonic()
            t_next = w0
            while time.monotonic() - w0 < seconds:
                t = time.monotonic()
                for i, link in enumerate(links):
                    link.send(State(device_id=i + 1, seq=seq, t_device=t, force=0.0, adc_raw=0,
                                    alpha=0.0, beta=0.0, d=0.0, pulses_us=(1500.0, 1500.0, 1500.0),
                                    mode=Mode.ACTIVE, reason=ModeReason.NONE))
                seq += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            w1, c1 = time.monotonic(), os.times()
        finally:
            _stop(peers)
            for link in links:
                link.close()
    wall = w1 - w0
    cpu = (c1.user - c0.user) + (c1.system - c0.system)
    return {"links": n, "seconds": round(wall, 3), "states_sent": seq * n,
            "commands_received": sum(got) - n0, "cpu_percent": round(100.0 * cpu / wall, 2)}


def _service(n: int, seconds: float, rate_hz: float, realtime_priority: int) -> dict[str, Any]:
    # the multi-thimble service loads numpy and the CLI imports this module:
    # deferred so that --help stays light
    from pi_thimble.multi import MultiService, open_rig_hardware, rig_links

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = rig_mod.from_dict(_rig_doc(n, endpoint, rate_hz, realtime_priority),
                            source="<bench>")
    hw = open_rig_hardware(rig)
    peers: list[subprocess.Popen[str]] = []
    try:
        multi = MultiService(rig, hw, [None] * n)
        with rig_links(rig, None, multi.services):
            try:
                peers = _peers(endpoint, [s.device_id for s in multi.services], rate_hz,
                               seconds + 25.0)
                t_wait = time.monotonic() + 20.0
                while (min(s.stats().commands_applied for s in multi.services) == 0
                       and time.monotonic() < t_wait):
                    multi.run(duration=0.5, shutdown=False)
                multi.run(duration=0.5, shutdown=False)
                base = [s.stats() for s in multi.services]
                over0 = multi.overruns
                for s in multi.services:
                    s.jitter_s = array("d")
                emus = [v.emulator for v in hw.views if v.emulator is not None]
                assert hw.shared is not None  # the bench runs over the emulated chips
                meter = hw.shared.meter
                e0 = sum(e.physics_cpu_s for e in emus)
                m0 = meter.cpu_s
                c0, w0 = os.times(), time.monotonic()
                multi.run(duration=seconds, shutdown=False)
                w1, c1 = time.monotonic(), os.times()
                e1 = sum(e.physics_cpu_s for e in emus)
                m1 = meter.cpu_s
                st = [s.stats() for s in multi.services]
                jit = [[x * 1e3 for x in s.jitter_s] for s in multi.services]
            finally:
                peer_out = _stop(peers)
    finally:
        hw.close()
    wall = w1 - w0
    cpu = (c1.user - c0.user) + (c1.system - c0.system)
    phys = e1 - e0
    emu = max(m1 - m0, phys)  # the meter's calls contain the physics' samples
    return {
        "thimbles": n, "seconds": round(wall, 3),
        "cpu_percent": round(100.0 * cpu / wall, 2),
        "emulator_physics_cpu_percent": round(100.0 * phys / wall, 2),
        "emulator_cpu_percent": round(100.0 * emu / wall, 2),
        "cpu_percent_service": round(100.0 * (cpu - emu) / wall, 2),
        "cpu_percent_service_with_chips": round(100.0 * (cpu - phys) / wall, 2),
        "overruns": multi.overruns - over0,
        "period_jitter_ms_p50": [round(percentile(j, 50), 4) for j in jit],
        "period_jitter_ms_p99": [round(percentile(j, 99), 4) for j in jit],
        "periods": [a.periods - b.periods for a, b in zip(st, base, strict=True)],
        "commands_applied": [a.commands_applied - b.commands_applied
                             for a, b in zip(st, base, strict=True)],
        "watchdog_trips": [a.watchdog_trips - b.watchdog_trips
                           for a, b in zip(st, base, strict=True)],
        "peer_states_received": [p.get("states") for p in peer_out],
    }


def run_bench_multi(n: int = 2, seconds: float = 10.0, rate_hz: float = 100.0,
                    realtime_priority: int = 0) -> dict[str, Any]:
    """The three phases and the ratios (see the module docstring)."""
    floor = _floor(n, seconds, rate_hz)
    one = _service(1, seconds, rate_hz, realtime_priority)
    many = _service(n, seconds, rate_hz, realtime_priority)

    def ratio(a: float, b: float) -> float:
        return round(a / b, 3) if b > 0 else math.nan

    return {
        "thimbles": n, "rate_hz": rate_hz, "seconds": seconds,
        "cpu_ratio_two_to_one": ratio(many["cpu_percent_service"], one["cpu_percent_service"]),
        "cpu_ratio_to_zenoh_floor": ratio(many["cpu_percent_service"], floor["cpu_percent"]),
        "overruns": many["overruns"],
        "period_jitter_ms_p99": many["period_jitter_ms_p99"],
        "cpu_percent_service_one": one["cpu_percent_service"],
        "cpu_percent_service_two": many["cpu_percent_service"],
        "cpu_percent_zenoh_floor": floor["cpu_percent"],
        # the same with only the physics subtracted (the emulated chips counted as service)
        "with_chips": {
            "cpu_ratio_two_to_one": ratio(many["cpu_percent_service_with_chips"],
                                          one["cpu_percent_service_with_chips"]),
            "cpu_ratio_to_zenoh_floor": ratio(many["cpu_percent_service_with_chips"],
                                              floor["cpu_percent"]),
        },
        "one": one, "two": many, "zenoh_floor": floor,
    }
