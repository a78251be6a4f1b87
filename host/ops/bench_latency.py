"""`thimble-host bench latency`: state and command latency against a raw Zenoh round trip.

One run, two processes. The device process (:mod:`pi_thimble.latency`) is the real device
service (DeviceService, the real drivers over the chip emulators or over a Pi's chips, a
ZenohLink in the device role) plus an echo and a samples queryable on its Zenoh session. This
process is the host: a ZenohLink in the host role and a ping publisher on one Zenoh session
(peer mode, explicit endpoint, multicast scouting off). Both use ``time.monotonic()``.

In each host slot (period ``(1 + SWEEP) / rate``) the host sends one Command (``t_host``
stamped just before the link's put) and, half a slot later, one ping with the commands' QoS.
The slot is a little longer than the device's period so the arrival of a command sweeps
every phase of the device's period once every ``1 / (SWEEP · rate)`` slots: with both rates
exact on one clock the phase would otherwise stay frozen for the whole run (always or never
colliding with the device's own period work).

Figures [µs]:

- state latency: the State's ``t_device`` (the device period's time, taken just before the
  ADC is read in that period: the FSR sample's time) → the host link's receive callback;
  only States published by the period (not mode-change States) are counted;
- command latency: ``t_host`` → the servo chip's register write that carried the command's
  pulses (the emulated PCA9685 stamps the end of its I2C write; on a Pi: the driver's write
  returned); only commands whose application wrote the chip are counted;
- zenoh round trip: host ping put → device echo → host pong callback (raw Zenoh, the same
  two sessions, the commands' QoS);
- ``overhead_ratio`` = max(state p50, command p50) / (round-trip p50 / 2): how much longer our
  slower one-way path takes than a raw Zenoh one-way trip (``state_overhead_ratio`` and
  ``cmd_overhead_ratio`` each on its own).

Clocks: on one Linux machine ``time.monotonic()`` is CLOCK_MONOTONIC, one clock for every
process, so device and host stamps compare directly (``clock = "shared"``). Against a device
on another machine (``--connect``), the device's clock is mapped onto the host's from the
ping-pong, NTP style: per window the round trip with the smallest RTT gives the offset
θ = t_dev − (t_send + t_recv)/2 (error at most half that RTT, from path asymmetry); a
straight-line fit through the windows' θ also takes out the drift of the two oscillators.

The pure part — that fit, the pairing of host and device samples, every figure and the goals
— is :mod:`host.ops.bench_latency_analysis` (re-exported here); this module runs the
processes and the Zenoh host side.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from array import array
from typing import TYPE_CHECKING, Any

import numpy as np
from pi_thimble.latency import PING, PONG, bench_key, decode_samples, set_process_realtime
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.net import free_port
from pi_thimble.protocol import Command, Message, State
from pi_thimble.zenoh_config import make_config
from pi_thimble.zenoh_session import join_zenoh_callback_threads

from host.controller.errors import ControllerError
from host.ops.bench_latency_analysis import (
    GOAL_MAX_SECONDS,
    GOAL_MAX_US,
    GOAL_OVERHEAD,
    GOAL_P99_US,
    HEADLINE,
    PATTERN_D0_M,
    PATTERN_D_M,
    PATTERN_D_N,
    PATTERN_TILT_N,
    PATTERN_TILT_RAD,
    ZERO_OFFSET,
    OffsetFit,
    analyse,
    best_of,
    command_pose,
    estimate_offset,
    evaluate_goals,
    max_pattern_step,
    overhead_ratio,
    pair_by_seq,
    percentile,
    summary_us,
)

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: the process side is here; the pure part is host.ops.bench_latency_analysis's,
#: re-exported
__all__ = [
    "SWEEP", "DEFAULT_PREFIX", "LatencyBenchError", "start_device", "stop_device",
    "run_latency", "format_table", "GOAL_MAX_SECONDS", "GOAL_MAX_US", "GOAL_OVERHEAD",
    "GOAL_P99_US", "HEADLINE", "PATTERN_D0_M", "PATTERN_D_M", "PATTERN_D_N", "PATTERN_TILT_N",
    "PATTERN_TILT_RAD", "ZERO_OFFSET", "OffsetFit", "analyse", "best_of", "command_pose",
    "estimate_offset", "evaluate_goals", "max_pattern_step", "overhead_ratio", "pair_by_seq",
    "percentile", "summary_us",
]

SWEEP = 0.01  #: host slot = (1 + SWEEP) device periods: the phase sweeps once per 1/SWEEP slots
DEFAULT_PREFIX = "bench"


class LatencyBenchError(ControllerError):
    """The benchmark could not run (device did not start, no data, reply missing)."""


# ----------------------------------------------------------------------------- processes


def start_device(endpoint: str, rate_hz: float, prefix: str, hardware: str,
                 config: str | None, realtime: int = 0) -> subprocess.Popen[str]:
    """The device process (:mod:`pi_thimble.latency`) listening on ``endpoint``."""
    cmd = [sys.executable, "-m", "pi_thimble.latency", "--listen", endpoint,
           "--rate", repr(float(rate_hz)), "--prefix", prefix, "--hardware", hardware,
           "--realtime", str(int(realtime))]
    if config:
        cmd += ["--config", config]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_device(proc: subprocess.Popen[str] | None, timeout: float = 10.0) -> str:
    """SIGTERM (the device ramps to its safe pose and exits), then SIGKILL; returns stderr."""
    if proc is None:
        return ""
    if proc.poll() is None:
        proc.terminate()
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err or ""


class _HostSide:
    """The host's Zenoh session: the thimble link (host role), the ping publisher and the
    pong subscriber; receive callbacks append to arrays (no locks on the hot path: one
    callback thread per entity appends, the main thread reads after the run)."""

    def __init__(self, endpoint: str, prefix: str, device_id: int,
                 conf: zenoh.Config | None = None) -> None:
        import zenoh
        self._state_cls = State
        self._pong = PONG
        self.clock = time.monotonic
        self.session = zenoh.open(conf if conf is not None else
                                  make_config(mode="peer", connect=[endpoint]))
        self.recording = False
        self.st_seq, self.st_t = array("q"), array("d")
        self.pong_seq, self.pong_t, self.pong_dev = array("q"), array("d"), array("d")
        self.any_state = threading.Event()
        self.any_pong = threading.Event()
        self.prefix, self.device_id = prefix, device_id
        self.link = ZenohLink(self.session, prefix=prefix, role="host", device_id=device_id,
                              on_message=self._on_state)
        self.ping_pub = self.session.declare_publisher(
            bench_key(prefix, device_id, "ping"), priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self.pong_sub = self.session.declare_subscriber(bench_key(prefix, device_id, "pong"),
                                                        self._on_pong)

    def _on_state(self, msg: Message) -> None:
        t = self.clock()
        if type(msg) is self._state_cls:
            self.any_state.set()
            if self.recording:
                self.st_seq.append(msg.seq)
                self.st_t.append(t)

    def _on_pong(self, sample: zenoh.Sample) -> None:
        t = self.clock()
        try:
            seq, _t_host, t_dev = self._pong.unpack(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a Zenoh callback: nothing may escape into Zenoh's thread
            log.exception("bad pong")
            return
        self.any_pong.set()
        if self.recording:
            self.pong_seq.append(seq)
            self.pong_t.append(t)
            self.pong_dev.append(t_dev)

    def query(self, what: bytes, timeout: float) -> bytes:
        replies = self.session.get(bench_key(self.prefix, self.device_id, "samples"),
                                   payload=what, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            log.warning("samples query answered with an error: %s",
                        reply.err.payload.to_string() if reply.err else "?")
        raise LatencyBenchError(f"the device did not answer the samples query {what!r} "
                                f"within {timeout} s")

    def close(self) -> None:
        for e in (self.pong_sub, self.ping_pub):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - closing: keep closing the rest
                log.debug("undeclare failed", exc_info=True)
        self.link.close()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closing: keep closing the rest
            log.debug("session close failed", exc_info=True)


def _send_loop(hs: _HostSide, seconds: float, rate_hz: float, k0: int, seq0: int,
               record: bool) -> tuple[int, int, dict[str, array]]:
    """Slots of (1 + SWEEP)/rate: a command at the slot start, a ping half a slot later."""
    clock = hs.clock
    slot = (1.0 + SWEEP) / rate_hz
    cmd_seq, cmd_t, cmd_ret = array("q"), array("d"), array("d")
    ping_t, ping_ret = array("d"), array("d")
    link, ping_pub, dev = hs.link, hs.ping_pub, hs.device_id
    pack = PING.pack
    t0 = clock()
    k = k0
    seq = seq0
    n_ping = 0
    t_next = t0
    while True:
        now = clock()
        if now - t0 >= seconds:
            break
        if t_next > now:
            time.sleep(t_next - now)
        a, b, d = command_pose(k)
        t = clock()
        link.send(Command(device_id=dev, seq=seq, t_host=t, alpha=a, beta=b, d=d, ttl=0.2,
                          epoch=link.epoch))
        t_ret = clock()
        if record:
            cmd_seq.append(seq)
            cmd_t.append(t)
            cmd_ret.append(t_ret)
        seq += 1
        k += 1
        t_ping = t_next + 0.5 * slot
        now = clock()
        if t_ping > now:
            time.sleep(t_ping - now)
        tp = clock()
        ping_pub.put(pack(n_ping if record else (1 << 62) + n_ping, tp))
        if record:
            ping_t.append(tp)
            ping_ret.append(clock())
        n_ping += 1
        t_next += slot
        if t_next < clock() - slot:  # fell behind (machine busy): do not burst to catch up
            t_next = clock()
    return k, seq, {"cmd_seq": cmd_seq, "cmd_t": cmd_t, "cmd_t_ret": cmd_ret,
                    "ping_t_send": ping_t, "ping_t_ret": ping_ret}


def run_latency(seconds: float = 10.0, rate_hz: float = 100.0, *, connect: str | None = None,
                zenoh_conf: Any = None, hardware: str = "emulated", config: str | None = None,
                prefix: str = DEFAULT_PREFIX, device_id: int = 1, warmup_s: float = 1.5,
                start_timeout_s: float = 30.0, realtime: int = 0) -> dict[str, Any]:
    """Run the benchmark once; return the figures (see the module docstring).

    connect: a device already running ``python -m pi_thimble.latency`` elsewhere (its clock
    is then estimated); None starts one over the emulator on a free loopback port.
    zenoh_conf: the host's session config for ``connect`` (the tools' Zenoh and TLS flags);
    None: peer mode, ``connect`` only.
    realtime: SCHED_FIFO priority (1..90) for both processes, every thread (0: normal
    scheduling). The host side is set in a helper thread that owns the host's Zenoh
    session, so the caller's own scheduling is left as it was.
    """
    if realtime:
        return _in_realtime_thread(realtime, seconds, rate_hz, connect=connect,
                                   zenoh_conf=zenoh_conf, hardware=hardware, config=config,
                                   prefix=prefix, device_id=device_id, warmup_s=warmup_s,
                                   start_timeout_s=start_timeout_s)
    return _run_latency(seconds, rate_hz, connect=connect, zenoh_conf=zenoh_conf,
                        hardware=hardware, config=config,
                        prefix=prefix, device_id=device_id, warmup_s=warmup_s,
                        start_timeout_s=start_timeout_s, realtime=0, sched="SCHED_OTHER")


def _in_realtime_thread(prio: int, *args: Any, **kw: Any) -> dict[str, Any]:
    """Run :func:`_run_latency` on a new thread that first switches itself to SCHED_FIFO, so
    every thread the host's Zenoh session creates from it inherits the policy."""
    out: list[dict[str, Any] | BaseException] = []

    def body() -> None:
        try:
            sched = set_process_realtime(prio)
            out.append(_run_latency(*args, **kw, realtime=prio, sched=sched))
        except BaseException as exc:  # noqa: BLE001 - re-raised on the caller's thread
            out.append(exc)

    t = threading.Thread(target=body, name="bench-latency-rt")
    t.start()
    t.join()
    if isinstance(out[0], BaseException):
        raise out[0]
    return out[0]


def _run_latency(seconds: float, rate_hz: float, *, connect: str | None,
                 zenoh_conf: zenoh.Config | None,
                 hardware: str,
                 config: str | None, prefix: str, device_id: int, warmup_s: float,
                 start_timeout_s: float, realtime: int, sched: str) -> dict[str, Any]:
    if not (seconds > 0 and math.isfinite(seconds)):
        raise LatencyBenchError(f"seconds = {seconds!r}: allowed > 0")
    if not (1.0 <= rate_hz <= 500.0):
        raise LatencyBenchError(f"rate = {rate_hz!r} Hz: allowed 1..500 (device loop 10..500)")
    proc: subprocess.Popen[str] | None = None
    hs: _HostSide | None = None
    err = ""
    clock = "estimated" if connect else "shared"
    try:
        if connect is None:
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            proc = start_device(endpoint, rate_hz, prefix, hardware, config, realtime)
        else:
            endpoint = connect
        hs = _HostSide(endpoint, prefix, device_id, zenoh_conf if connect else None)
        deadline = time.monotonic() + start_timeout_s
        k, seq = 0, int(time.time() * 1000) % (1 << 31)
        while not (hs.any_state.is_set() and hs.any_pong.is_set()):
            if proc is not None and proc.poll() is not None:
                raise LatencyBenchError(f"the device process exited with {proc.returncode}")
            if time.monotonic() > deadline:
                raise LatencyBenchError(f"no State or pong from the device at {endpoint} "
                                        f"within {start_timeout_s} s")
            k, seq, _ = _send_loop(hs, 0.1, rate_hz, k, seq, record=False)
        k, seq, _ = _send_loop(hs, warmup_s, rate_hz, k, seq, record=False)
        meta0 = json.loads(hs.query(b"reset", timeout=10.0) or b"{}")
        hs.recording = True
        gc.collect()
        gc.freeze()
        cpu0 = _cpu_times()
        t_start = time.monotonic()
        k, seq, sent = _send_loop(hs, seconds, rate_hz, k, seq, record=True)
        wall = time.monotonic() - t_start
        cpu1 = _cpu_times()
        time.sleep(0.005)  # the last command and pong arrive; the watchdog (50 ms) not yet
        raw = hs.query(b"fetch", timeout=60.0)
        hs.recording = False
        meta, series = decode_samples(raw)
        host = {k_: np.frombuffer(v, dtype=np.float64 if v.typecode == "d" else np.int64)
                for k_, v in sent.items()}
        host["st_seq"] = np.frombuffer(hs.st_seq, dtype=np.int64).copy()
        host["st_t_rx"] = np.frombuffer(hs.st_t, dtype=np.float64).copy()
        host["pong_seq"] = np.frombuffer(hs.pong_seq, dtype=np.int64).copy()
        host["pong_t_rx"] = np.frombuffer(hs.pong_t, dtype=np.float64).copy()
        host["pong_t_dev"] = np.frombuffer(hs.pong_dev, dtype=np.float64).copy()
        n = min(host["st_seq"].size, host["st_t_rx"].size)  # a callback may be mid-append
        host["st_seq"], host["st_t_rx"] = host["st_seq"][:n], host["st_t_rx"][:n]
        n = min(host["pong_seq"].size, host["pong_t_rx"].size, host["pong_t_dev"].size)
        for key in ("pong_seq", "pong_t_rx", "pong_t_dev"):
            host[key] = host[key][:n]
        dev = {k_: np.frombuffer(v, dtype=np.float64 if v.typecode == "d" else
                                 (np.int8 if v.typecode == "b" else np.int64))
               for k_, v in series.items()}
        meta = _window_meta(meta0, meta)
        result = analyse(host, dev, meta, clock, wall, rate_hz)
    finally:
        gc.unfreeze()
        if hs is not None:
            hs.close()
        err = stop_device(proc)
        join_zenoh_callback_threads()
    result["host_command_rate_hz"] = round(rate_hz / (1.0 + SWEEP), 3)
    result["scheduling"] = {"host": sched, "device": result["device"].get("scheduling")}
    result["endpoint"] = endpoint
    result["clock_note"] = (
        "device and host on one machine: time.monotonic() is CLOCK_MONOTONIC, one clock for "
        "both processes; no offset applied" if clock == "shared" else
        "device on another machine: device times mapped to the host clock by the ping-pong "
        "fit (min-RTT sample per 5 s window, line through them); error <= half the minimum "
        "round trip")
    result["machine"] = {"cpus": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
                         "python": sys.version.split()[0], **_cpu_share(cpu0, cpu1)}
    if err.strip():
        log.debug("device stderr:\n%s", err)
    return result


def _cpu_times() -> list[int] | None:
    """The machine's total CPU time counters (/proc/stat "cpu" line, in clock ticks)."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            return [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def _cpu_share(c0: list[int] | None, c1: list[int] | None) -> dict[str, float]:
    """Busy and stolen (hypervisor) share of all CPUs over the window [% of all cores]."""
    if not c0 or not c1 or len(c0) < 8 or len(c1) < 8:
        return {}
    d = [b - a for a, b in zip(c0, c1, strict=False)]
    total = sum(d[:8]) or 1
    idle = d[3] + d[4]  # idle + iowait
    return {"machine_busy_percent": round(100.0 * (total - idle) / total, 1),
            "machine_steal_percent": round(100.0 * d[7] / total, 2)}


def _window_meta(m0: dict[str, Any], m1: dict[str, Any]) -> dict[str, Any]:
    """The device's counters over the measurement window (fetch minus reset)."""
    out = dict(m1)
    for key in ("periods", "overruns", "commands_applied", "rejected", "watchdog_trips",
                "faults", "pings"):
        if isinstance(m1.get(key), int) and isinstance(m0.get(key), int):
            out[key] = m1[key] - m0[key]
    out.pop("t_device_now", None)
    return out


# ----------------------------------------------------------------------------- output


def format_table(r: dict[str, Any]) -> str:
    """A readable summary of one result."""
    lines = [f"latency over {r['seconds']:.1f} s, device loop {r['rate_hz']:g} Hz "
             f"(commands {r['host_command_rate_hz']:g} Hz), clock {r['clock']}",
             f"{'':24} {'p50 µs':>9} {'p99 µs':>9} {'max µs':>9} {'samples':>8}"]
    for name, key, n in (("state (FSR→host)", "state_latency", "state_samples"),
                         ("command (host→chip)", "cmd_latency", "cmd_samples")):
        lines.append(f"{name:24} {r[key + '_us_p50']:>9.1f} {r[key + '_us_p99']:>9.1f} "
                     f"{r[key + '_us_max']:>9.1f} {r[n]:>8}")
    lines.append(f"{'zenoh round trip':24} {r['zenoh_rtt_us_p50']:>9.1f} "
                 f"{r['zenoh_rtt_us_p99']:>9.1f} {r['zenoh_rtt_us_max']:>9.1f} "
                 f"{r['zenoh_rtt_samples']:>8}")
    lines.append(f"overhead_ratio {r['overhead_ratio']:.2f} (state {r['state_overhead_ratio']:.2f}"
                 f", command {r['cmd_overhead_ratio']:.2f}; one-way p50 / half the RTT p50)")
    lines.append(f"lost: states {r['states_lost']}, commands {r['commands_lost']}, pings "
                 f"{r['pings_lost']}; commands not written {r['commands_not_written']}, held "
                 f"back {r['commands_held_back']}")
    for title, key in (("command stages", "stages_cmd_us"), ("state stages", "stages_state_us")):
        lines.append(f"{title} (p50 / p99 µs):")
        for name, s in r[key].items():
            lines.append(f"  {name:34} {s['p50']:>8.1f} {s['p99']:>8.1f}")
    if r.get("repeat", 1) > 1:
        lines.append(f"best of {r['repeat']} runs (smallest worse p99); spread over the runs:")
        for k, (lo, hi) in r["spread"].items():
            lines.append(f"  {k:34} {lo:>9.1f} .. {hi:.1f}")
    g = r["goals"]
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in g.items()))
    lines.append(f"clock: {r['clock_note']}")
    lines.append(f"scheduling: host {r['scheduling']['host']}, device "
                 f"{r['scheduling']['device']}")
    m = r["machine"]
    lines.append(f"machine: {m['cpus']} CPUs, load average {m['loadavg_1min']}, busy "
                 f"{m.get('machine_busy_percent', '?')} %, stolen "
                 f"{m.get('machine_steal_percent', '?')} % during the window")
    return "\n".join(lines)
