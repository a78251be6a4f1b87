"""`thimble-host bench latency`: the pure parts, and one short real run (no timing goals).

The real run starts the device process (the real DeviceService over the chip emulators, a
ZenohLink on a free loopback port) and measures 2.5 s (both processes under SCHED_FIFO 5 where
allowed, so that a machine busy with other jobs does not starve them); the test checks the
structure, that the sample counts match rate × time, that latencies are positive, finite and
ordered, and that the device process is gone afterwards. Speed is the benchmark's business,
not the test's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from array import array

import numpy as np
import pytest
from pi_thimble import latency as dev_lat

from host.ops import bench_latency as bl

# ----------------------------------------------------------------------------- pure parts


def test_percentile_nearest_rank():
    xs = list(range(1, 101))  # 1..100
    assert bl.percentile(xs, 50) == 50
    assert bl.percentile(xs, 99) == 99
    assert bl.percentile(xs, 100) == 100
    assert bl.percentile(xs, 0) == 1
    assert bl.percentile([3.0, math.nan, 1.0, 2.0], 50) == 2.0  # NaN ignored
    assert math.isnan(bl.percentile([], 50))
    assert math.isnan(bl.percentile([math.nan], 99))


def test_summary_us_converts_and_orders():
    rng = np.random.default_rng(1)
    xs = rng.exponential(200e-6, size=5000)
    s = bl.summary_us(xs)
    assert s["n"] == 5000
    assert s["min"] <= s["p50"] <= s["p99"] <= s["max"]
    assert s["p50"] == pytest.approx(np.percentile(xs, 50) * 1e6, rel=0.01)
    assert bl.summary_us([])["n"] == 0


def _pings(offset: float, drift: float, n: int = 4000, seed: int = 0):
    """Synthetic ping-pong: one-way delays 40 µs + exponential queueing, asymmetric."""
    rng = np.random.default_rng(seed)
    t_send = 100.0 + np.arange(n) * 0.01  # host clock [s]
    up = 40e-6 + rng.exponential(80e-6, n)
    down = 40e-6 + rng.exponential(80e-6, n)
    t_echo_host = t_send + up
    t_dev = t_echo_host + offset + drift * (t_echo_host - 100.0)
    t_recv = t_echo_host + down
    return t_send, t_dev, t_recv


def test_estimate_offset_recovers_offset_and_drift():
    t_send, t_dev, t_recv = _pings(offset=12.345678, drift=40e-6)
    fit = bl.estimate_offset(t_send, t_dev, t_recv, window_s=2.0)
    assert fit.windows == 20
    # the offset at the middle of the run, and the drift (40 ppm)
    mid = 120.0
    true = 12.345678 + 40e-6 * (mid - 100.0)
    assert fit.offset_at(mid) == pytest.approx(true, abs=10e-6)
    assert fit.b == pytest.approx(40e-6, abs=2e-6)
    assert fit.rtt_min < 120e-6
    # device times map back onto the host clock: the echo's device time → its host time
    t_echo_host = t_dev - 12.345678  # approximately; the exact inverse below
    exact = (t_dev - 12.345678 + 40e-6 * 100.0) / (1.0 + 40e-6)
    assert np.max(np.abs(fit.to_host(t_dev) - exact)) < 10e-6
    assert np.max(np.abs(fit.to_host(t_dev) - t_echo_host)) < 5e-3  # drift: ms over 40 s


def test_estimate_offset_one_window_and_errors():
    t_send, t_dev, t_recv = _pings(offset=-0.5, drift=0.0, n=100)
    fit = bl.estimate_offset(t_send, t_dev, t_recv, window_s=100.0)
    assert fit.windows == 1 and fit.b == 0.0
    assert fit.a == pytest.approx(-0.5, abs=fit.rtt_min / 2 + 1e-9)
    with pytest.raises(ValueError):
        bl.estimate_offset([], [], [])
    with pytest.raises(ValueError):
        bl.estimate_offset([1.0], [1.0], [0.5])  # received before sent: no usable sample
    with pytest.raises(ValueError):
        bl.estimate_offset([1.0, 2.0], [1.0], [1.1])


def test_zero_offset_is_identity():
    t = np.array([1.0, 2.5])
    assert np.array_equal(bl.ZERO_OFFSET.to_host(t), t)


def test_command_pattern_stays_under_the_rate_limits_and_changes_every_command():
    from pi_thimble.kinematics import PlatformGeometry, pulses_for_pose
    from pi_thimble.limits import DeviceLimits, round_pulses_jointly

    lim = DeviceLimits()
    poses = np.array([bl.command_pose(k) for k in range(5000)])
    steps = np.abs(np.diff(poses, axis=0))
    dt_min = bl.max_pattern_step(lim.max_tilt_rate_rad_s, lim.max_d_rate_m_s)
    # a command applied 1.5 ms or more after the device's previous drive (of a 10 ms period)
    # is not held back; the bench's test allows a quarter of them to be
    assert dt_min <= 1.5e-3
    assert np.all(steps[:, :2].max(axis=1) <= lim.max_tilt_rate_rad_s * dt_min + 1e-15)
    assert np.all(steps[:, 2] <= lim.max_d_rate_m_s * dt_min + 1e-15)
    # every command changes what the PCA9685 sends (its 4.88 µs counts, the channels rounded
    # jointly as the device does), so every command writes the chip and is timed
    step_us = 1e6 / 50.0 / 4096.0
    g = PlatformGeometry()
    counts = [round_pulses_jointly(pulses_for_pose(g, *p)[0], step_us, lim.pulse_min_us,
                                   lim.pulse_max_us) for p in poses]
    assert all(a != b for a, b in zip(counts, counts[1:], strict=False))
    assert np.all((poses[:, 2] >= 0) & (poses[:, 2] <= lim.d_max_m))


def test_pair_by_seq():
    ih, idv = bl.pair_by_seq(np.array([5, 6, 7, 9]), np.array([9, 7, 8, 5]))
    assert sorted(zip(ih.tolist(), idv.tolist(), strict=True)) == [(0, 3), (2, 1), (3, 0)]


def test_overhead_ratio_and_goals():
    assert bl.overhead_ratio(150.0, 200.0) == pytest.approx(1.5)
    assert math.isnan(bl.overhead_ratio(math.nan, 200.0))
    r = {"state_latency_us_p99": 900.0, "cmd_latency_us_p99": 1100.0, "overhead_ratio": 1.2,
         "state_latency_us_max": 2000.0, "cmd_latency_us_max": math.nan, "seconds": 60.0}
    g = bl.evaluate_goals(r)
    assert g["state_p99_le_1000us"] and not g["cmd_p99_le_1000us"]
    assert g["overhead_ratio_le_1_5"] and g["state_max_le_3000us"]
    assert not g["cmd_max_le_3000us"] and not g["max_goal_run_long_enough"]
    assert not g["all_met"]


def test_samples_wire_round_trip():
    series = {"a": array("d", [1.5, math.nan, -2.0]), "s": array("q", [1, 2, 3]),
              "f": array("b", [0, 1, 7])}
    meta, out = dev_lat.decode_samples(dev_lat.encode_samples({"x": 1}, series))
    assert meta == {"x": 1}
    assert out["a"].tolist()[0] == 1.5 and math.isnan(out["a"][1])
    assert out["s"].tolist() == [1, 2, 3] and out["f"].tolist() == [0, 1, 7]
    raw = dev_lat.encode_samples({}, series)
    with pytest.raises(ValueError):
        dev_lat.decode_samples(raw[:-3])


def test_analyse_synthetic():
    """analyse() pairs by seq, counts losses and computes stages on synthetic samples."""
    n = 50
    t_host = 10.0 + np.arange(n) * 0.01
    seq = np.arange(100, 100 + n)
    host = {"cmd_seq": seq, "cmd_t": t_host, "cmd_t_ret": t_host + 20e-6,
            "ping_t_send": t_host + 0.005, "pong_seq": np.arange(n - 1),
            "pong_t_rx": t_host[:-1] + 0.005 + 200e-6,
            "pong_t_dev": t_host[:-1] + 0.005 + 100e-6,
            "st_seq": np.arange(n - 2), "st_t_rx": t_host[:-2] + 0.002 + 300e-6}
    keep = np.arange(1, n)  # the first command never arrived
    base = t_host[keep]
    dev = {"cmd_seq": seq[keep], "cmd_t_host": base, "cmd_t_cb": base + 150e-6,
           "cmd_t_lock": base + 155e-6, "cmd_t_ik0": base + 180e-6, "cmd_t_ik1": base + 200e-6,
           "cmd_t_drv": base + 230e-6, "cmd_t_chip": base + 229e-6,
           "cmd_t_applied": base + 232e-6,
           "cmd_flags": np.full(keep.size, dev_lat.FLAG_WRITTEN, dtype=np.int8),
           "st_seq": np.arange(n), "st_t_device": t_host + 0.002,
           "st_t_conv": t_host + 0.002 + 50e-6, "st_t_adc": t_host + 0.002 + 60e-6,
           "st_t_put": t_host + 0.002 + 100e-6, "st_t_put_ret": t_host + 0.002 + 120e-6,
           "st_flags": np.full(n, dev_lat.FLAG_PERIOD, dtype=np.int8)}
    r = bl.analyse(host, dev, {}, "shared", 0.5, 100.0)
    assert r["cmd_samples"] == n - 1 and r["commands_lost"] == 1
    assert r["cmd_latency_us_p50"] == pytest.approx(229.0, abs=0.2)
    assert r["state_samples"] == n - 2 and r["states_lost"] == 0  # the last two in flight
    assert r["state_latency_us_p50"] == pytest.approx(300.0, abs=0.2)
    assert r["zenoh_rtt_us_p50"] == pytest.approx(200.0, abs=0.2)
    assert r["pings_lost"] == 1
    assert r["overhead_ratio"] == pytest.approx(300.0 / 100.0, rel=1e-3)
    assert r["stages_cmd_us"]["ik_and_pulse_limits"]["p50"] == pytest.approx(20.0, abs=0.2)
    assert r["clock_offset_check_us"] == pytest.approx(0.0, abs=1.0)


# ----------------------------------------------------------------------------- a real run


@pytest.mark.timeout(120)
def test_bench_latency_short_real_run():
    seconds, rate = 2.5, 100.0
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "latency", "--seconds",
         str(seconds), "--rate", str(rate), "--realtime", "5", "--json"],
        capture_output=True, text=True, timeout=110)
    assert out.returncode == 0, out.stdout + out.stderr
    r = json.loads(out.stdout)
    keys = ("state_latency_us_p50", "state_latency_us_p99", "state_latency_us_max",
            "cmd_latency_us_p50", "cmd_latency_us_p99", "cmd_latency_us_max",
            "zenoh_rtt_us_p50", "zenoh_rtt_us_p99", "overhead_ratio", "state_samples",
            "cmd_samples", "zenoh_rtt_samples", "states_lost", "commands_lost", "pings_lost",
            "seconds", "rate_hz", "goals", "stages_cmd_us", "stages_state_us", "clock")
    for k in keys:
        assert k in r, k
    assert r["clock"] == "shared"
    assert r["seconds"] == pytest.approx(seconds, abs=0.5)
    # counts: the device publishes one state per period (`rate` per second; a period missed
    # on a busy machine is an overrun and publishes nothing), the host sends `rate/(1+SWEEP)`
    # commands and as many pings; a busy machine may lose or delay a few, not many
    msg = json.dumps({k: r[k] for k in r if not k.startswith("stages")})
    dev = r["device"]
    expected_states = rate * r["seconds"]
    expected_cmds = rate / (1 + bl.SWEEP) * r["seconds"]
    assert 0.85 * expected_states <= dev["periods"] + dev["overruns"] \
        <= 1.1 * expected_states + 3, msg
    assert 0.9 * dev["periods"] - 3 <= r["state_samples"] + r["states_lost"] \
        <= dev["periods"] + 3, msg
    assert r["state_samples"] >= 0.5 * expected_states, msg
    assert r["states_lost"] <= 0.1 * expected_states + 2, msg
    assert 0.6 * expected_cmds <= r["commands_sent"] <= expected_cmds + 2, msg
    assert 0.8 * r["commands_sent"] - 2 <= r["cmd_samples"] <= r["commands_sent"], msg
    assert 0.8 * r["commands_sent"] - 2 <= r["zenoh_rtt_samples"] <= r["commands_sent"], msg
    # a command is held back by the rate limiter, or applied without a chip write (SAFE
    # after a watchdog trip), only when the machine delays the host or the device by tens
    # of ms (load average 10 seen); under heavy load Zenoh also drops some puts
    # (CongestionControl.DROP), hence the 60-80 % floors above
    assert r["commands_not_written"] <= 0.05 * r["commands_sent"] + 1, msg
    assert r["commands_held_back"] <= 0.25 * r["commands_sent"] + 1, msg
    for name in ("state_latency", "cmd_latency", "zenoh_rtt"):
        p50, p99 = r[f"{name}_us_p50"], r[f"{name}_us_p99"]
        mx = r.get(f"{name}_us_max")
        assert math.isfinite(p50) and math.isfinite(p99) and p50 > 0
        assert p50 <= p99 <= mx
    assert math.isfinite(r["overhead_ratio"]) and r["overhead_ratio"] > 0
    assert set(r["goals"]) >= {"state_p99_le_1000us", "cmd_p99_le_1000us",
                               "overhead_ratio_le_1_5", "state_max_le_3000us",
                               "cmd_max_le_3000us", "all_met"}
    assert all(isinstance(v, bool) for v in r["goals"].values())
    # the device stayed ACTIVE: no rejection, no fault
    assert r["device"]["rejected"] == 0 and r["device"]["faults"] == 0
    # stages are causal on one clock
    st = r["stages_cmd_us"]
    for k in ("host_stamp_to_device_callback", "ik_and_pulse_limits",
              "ik_end_to_driver_return"):
        assert st[k]["p50"] > 0
    assert r["stages_state_us"]["period_start_to_adc_read_done"]["p50"] >= 0
    # on one machine the ping-pong's offset check sees ~0 (within half the least round trip)
    assert abs(r["clock_offset_check_us"]) <= r["clock_offset_check_bound_us"] + 1.0
    # the device process the command started is gone
    import psutil

    left = [q for q in psutil.process_iter(["cmdline"])
            if r["endpoint"] in " ".join(q.info["cmdline"] or [])]
    assert not left, left


def test_bench_latency_rejects_bad_arguments():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "latency", "--seconds", "0"],
        capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--seconds" in out.stderr


def test_remote_clock_path_on_loopback():
    """--connect to a device started separately: the clock is estimated from the ping-pong
    and, on one machine, comes out near zero offset and drift."""
    port = bl.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = bl.start_device(ep, 100.0, "bench", "emulated", None)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert json.loads(line)["ready"] is True
        r = bl.run_latency(2.0, 100.0, connect=ep, warmup_s=0.5)
    finally:
        bl.stop_device(proc)
    assert proc.poll() is not None
    assert r["clock"] == "estimated"
    assert abs(r["clock_offset_us"]) <= r["clock_offset_check_bound_us"] + 1.0
    assert r["cmd_samples"] > 50 and r["state_samples"] > 50  # ~200 each on a quiet machine
    assert r["cmd_latency_us_p50"] > 0 and r["state_latency_us_p50"] > 0


def test_best_of_picks_the_smallest_worse_p99_and_reports_the_spread():
    def run(s99: float, c99: float) -> dict:
        r = {k: 1.0 for k in bl.HEADLINE}
        r.update(state_latency_us_p99=s99, cmd_latency_us_p99=c99)
        return r

    runs = [run(900.0, 1200.0), run(1000.0, 950.0), run(math.nan, 10.0)]
    b = bl.best_of(runs)
    assert b["state_latency_us_p99"] == 1000.0 and b["repeat"] == 3
    assert b["spread"]["cmd_latency_us_p99"] == [10.0, 1200.0]
    assert len(b["runs"]) == 3
    with pytest.raises(ValueError):
        bl.best_of([])
