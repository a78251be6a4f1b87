"""``thimble-host ros2 bench``: from a wrench published on ROS 2 to the thimble's force set
point, beside ROS 2's own one-way latency of the same messages.

One run, four processes on this machine: a ROS 2 node publishing geometry_msgs/WrenchStamped
at ``rate_hz`` (stamped with the wall clock just before each publish), the haptic device of
``thimble-host ros2 haptic`` (host.ros2.haptic: its own ROS 2 node subscribing, this process
rendering through the backward mapping and sending one FORCE command), and the real device
service over the chip emulators with the latency benchmark's stamps (:mod:`pi_thimble.latency`,
as ``bench latency`` runs it). Every message's grasp force differs from the last, so each
makes a new set point.

Figures [ms], p50 / p99 / max over the messages:

- ``ros2_one_way``: the publish → the subscribing node's callback (raw ROS 2, Fast DDS on
  localhost);
- ``node_to_host``: that callback → this process (the pipe from the node);
- ``host_to_sent``: the backward mapping and the commands put on Zenoh;
- ``sent_to_setpoint``: the command's ``t_host`` → the device service has applied it as its
  set point (``on_command_applied``);
- ``publish_to_setpoint``: the whole path, the figure the goal (≤ 5 ms p99) is about.

Clocks: the publisher's stamp is the wall clock; it is mapped onto CLOCK_MONOTONIC (the other
stamps) with this process's offset between the two, read at the start and the end of the
run (their difference is reported: NTP slewing the wall clock during a run shows there).

``--realtime-priority PRIO`` runs every process and thread of the run at SCHED_FIFO PRIO (as
``bench latency --realtime-priority`` does): on a machine shared with other work it shows what
the path costs when it is not waiting for a core. Needs root or an RLIMIT_RTPRIO; it says so
when it is not applied.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh
from pi_thimble.latency import bench_key, decode_samples, set_process_realtime
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.net import free_port
from pi_thimble.zenoh_config import make_config

from host.bridge.client import ThimbleClient
from host.ops.bench_latency import start_device, stop_device
from host.ops.bench_session import machine
from host.ros2.env import Ros2Error
from host.ros2.haptic import HapticConfig, HapticDevice
from host.ros2.process import NodeProcess

__all__ = ["run_bench", "format_bench", "GOAL_P99_MS"]

log = logging.getLogger(__name__)

GOAL_P99_MS = 5.0  #: publish → set point, p99 [ms]
PREFIX = "bench"
DEVICE_ID = 1
TOPIC = "/bench/grasp"


def _offset_s() -> float:
    """Wall clock − monotonic clock [s], the smallest of a few reads' spans."""
    best = (math.inf, 0.0)
    for _ in range(20):
        a = time.monotonic()
        w = time.time()
        b = time.monotonic()
        best = min(best, (b - a, w - (a + b) / 2))
    return best[1]


def _fig(a: np.ndarray) -> dict[str, float]:
    a = a[np.isfinite(a)] * 1e3
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {"p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3),
            "n": int(a.size)}


def _query(session: zenoh.Session, what: bytes, timeout: float = 30.0) -> bytes:
    for reply in session.get(bench_key(PREFIX, DEVICE_ID, "samples"), payload=what,
                             timeout=timeout):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
    raise Ros2Error(f"the device did not answer the samples query {what!r}")


def run_bench(seconds: float = 10.0, rate_hz: float = 100.0, *,
              domain_id: int | None = None, warmup_s: float = 1.0,
              realtime: int = 0) -> dict[str, Any]:
    """The figures of one run (module doc). ``realtime``: SCHED_FIFO priority 1..90 for every
    process and thread of the run (0: normal scheduling): the run happens in a helper thread
    set to it, whose threads and child processes (the ROS 2 nodes, the device) inherit it."""
    if not realtime:
        return _run(seconds, rate_hz, domain_id, warmup_s, 0, "SCHED_OTHER")
    out: list[dict[str, Any]] = []
    errors: list[BaseException] = []

    def body() -> None:
        try:
            sched = set_process_realtime(realtime)
            out.append(_run(seconds, rate_hz, domain_id, warmup_s, realtime, sched))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread below
            errors.append(exc)

    th = threading.Thread(target=body, name="ros2-bench-rt")
    th.start()
    th.join()
    if errors:
        raise errors[0]
    return out[0]


def _run(seconds: float, rate_hz: float, domain_id: int | None, warmup_s: float,
         realtime: int, sched: str) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_device(endpoint, 100.0, PREFIX, "emulated", None, realtime)
    session = None
    client = None
    dev: HapticDevice | None = None
    pub: NodeProcess | None = None
    stop = threading.Event()
    th: threading.Thread | None = None
    try:
        session = zenoh.open(make_config(mode="peer", connect=[endpoint]))
        client = ThimbleClient(ZenohLink(session, PREFIX, "host", DEVICE_ID), owns_link=True)
        deadline = time.monotonic() + 30.0
        while client.state() is None:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise Ros2Error(f"no State from the bench device at {endpoint}: "
                                f"{stop_device(proc)[-500:]}")
            time.sleep(0.05)
        dev = HapticDevice({"thumb": client}, HapticConfig(grasp_topic=TOPIC),
                           domain_id=domain_id)
        pub = NodeProcess({"node": "thimble_bench_publisher"}, domain_id=domain_id)
        th = threading.Thread(target=dev.run, kwargs={"stop": stop}, daemon=True)
        th.start()
        k = 0

        def publish_for(span: float) -> None:
            nonlocal k
            nxt = time.monotonic()
            end = nxt + span
            while time.monotonic() < end:
                assert pub is not None
                pub.send(("wrench_out", TOPIC, (0.0, 0.0, 6.0 + 4.0 * ((k % 7) / 6.0))))
                k += 1
                nxt += 1.0 / rate_hz
                time.sleep(max(0.0, nxt - time.monotonic()))

        # discovery: publish until the device renders what is published
        deadline = time.monotonic() + 30.0
        while dev.received["grasp"] == 0:
            if time.monotonic() > deadline:
                raise Ros2Error("the haptic device's node received nothing from the bench "
                                "publisher within 30 s (ROS 2 discovery)")
            publish_for(0.1)
        publish_for(warmup_s)
        time.sleep(0.05)
        _query(session, b"reset")
        n0 = len(dev.log.t_in)
        off0 = _offset_s()
        load0 = machine()["loadavg"]
        publish_for(seconds)
        time.sleep(0.05)
        off1 = _offset_s()
        meta, series = decode_samples(_query(session, b"fetch"))
        lg = dev.log
        stop.set()
    finally:
        stop.set()
        if th is not None:
            th.join(5.0)
        node_stats = {}
        if pub is not None:
            node_stats["publisher"] = pub.close()
        if dev is not None:
            node_stats["haptic"] = dev.close()
        if client is not None:
            client.close()
        if session is not None:
            session.close()
        stop_device(proc)
    off = (off0 + off1) / 2
    t_pub = np.asarray(lg.stamp_ns[n0:], dtype=np.float64) * 1e-9 - off
    t_rx = np.asarray(lg.t_rx[n0:])
    t_in = np.asarray(lg.t_in[n0:])
    t_sent = np.asarray(lg.t_sent[n0:])
    seqs = lg.seqs[n0:]
    applied = dict(zip(np.frombuffer(series["cmd_seq"], dtype=np.int64).tolist(),
                       np.frombuffer(series["cmd_t_applied"], dtype=np.float64).tolist(),
                       strict=True))
    host_t = dict(zip(np.frombuffer(series["cmd_seq"], dtype=np.int64).tolist(),
                      np.frombuffer(series["cmd_t_host"], dtype=np.float64).tolist(),
                      strict=True))
    t_set = np.array([applied.get(s[0], math.nan) if s else math.nan for s in seqs])
    t_host = np.array([host_t.get(s[0], math.nan) if s else math.nan for s in seqs])
    r = {
        "messages": int(t_in.size), "published": k, "rate_hz": rate_hz, "seconds": seconds,
        "matched_setpoints": int(np.isfinite(t_set).sum()),
        "ros2_one_way_ms": _fig(t_rx - t_pub),
        "node_to_host_ms": _fig(t_in - t_rx),
        "host_to_sent_ms": _fig(t_sent - t_in),
        "sent_to_setpoint_ms": _fig(t_set - t_host),
        "publish_to_setpoint_ms": _fig(t_set - t_pub),
        "goal_p99_ms": GOAL_P99_MS, "scheduling": sched,
        "clock_offset_drift_us": round((off1 - off0) * 1e6, 3),
        "loadavg_at_start": load0, "machine": machine(),
        "device": {k_: v for k_, v in meta.items() if k_ in ("loop_hz", "device_id")},
        "nodes": node_stats,
    }
    tot = r["publish_to_setpoint_ms"]["p99"]
    r["goal_met"] = bool(math.isfinite(tot) and tot <= GOAL_P99_MS)
    return r


def format_bench(r: dict[str, Any]) -> str:
    lines = [f"ros2 bench: {r['messages']} wrenches at {r['rate_hz']:g} Hz over "
             f"{r['seconds']:g} s, {r['matched_setpoints']} set points matched; load "
             f"{r['machine']['loadavg']} on {r['machine']['cpus']} CPUs; {r['scheduling']}"]
    for key, what in (("ros2_one_way_ms", "ROS 2 one way (publish → node callback)"),
                      ("node_to_host_ms", "node → host (pipe)"),
                      ("host_to_sent_ms", "backward mapping + command put"),
                      ("sent_to_setpoint_ms", "command → device set point"),
                      ("publish_to_setpoint_ms", "publish → device set point")):
        f = r[key]
        lines.append(f"  {what:<42} p50 {f['p50']:7.3f}  p99 {f['p99']:7.3f}  max "
                     f"{f['max']:7.3f} ms")
    lines.append(f"  goal: publish → set point p99 ≤ {r['goal_p99_ms']:g} ms: "
                 f"{'met' if r['goal_met'] else 'MISSED'}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(json.dumps(run_bench(3.0), default=str))
