"""The latency benchmark's pure part (``thimble-host bench latency``,
:mod:`host.ops.bench_latency`): percentiles, the device clock fitted onto the host's from
the ping-pong, the command pattern, the pairing of host and device samples by sequence number,
every figure and the goals. Arrays in, numbers out: no processes, no Zenoh. The figures are
described in :mod:`host.ops.bench_latency`."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pi_thimble.latency import FLAG_CHANGED, FLAG_HELD, FLAG_PERIOD, FLAG_WRITTEN

GOAL_P99_US = 1000.0
GOAL_OVERHEAD = 1.5
GOAL_MAX_US = 3000.0
GOAL_MAX_SECONDS = 600.0  #: the issue asks for the maximum over a run this long [s]
#: the command pattern: every command must change what the servo chip sends, and the chip
#: sends whole counts (a PCA9685 count is 4.88 µs, about 0.085 mm of platform travel; the
#: device rounds the three channels jointly and writes the chip only when a count changes).
#: So d alternates between two heights ``PATTERN_D_M`` apart (1.4 counts: every command moves
#: each channel by one count at least), within the 0.1 m/s rate limit when the command comes
#: 1.2 ms or more after the device's previous drive; one closer to it is held back (applied
#: in part, which still changes a count, and counted as ``commands_held_back``). The tilt
#: turns in slow circles beside it.
PATTERN_TILT_RAD = 0.05  #: amplitude of α and β [rad]
PATTERN_TILT_N = 2000  #: commands per tilt cycle (step ≤ 2π·0.05/2000 = 0.16 mrad)
PATTERN_D0_M = 0.002  #: the lower height [m]
PATTERN_D_M = 0.00012  #: the step between the two heights [m]
PATTERN_D_N = 2  #: commands per displacement cycle (a square wave)


def percentile(xs: Sequence[float] | np.ndarray, q: float) -> float:
    """Nearest-rank percentile ``q`` ∈ [0, 100] of the finite values of ``xs`` (NaN if none):
    the smallest value with at least q % of the samples at or below it."""
    a = np.asarray(xs, dtype=float)
    a = np.sort(a[np.isfinite(a)])
    if a.size == 0:
        return math.nan
    k = min(a.size - 1, max(0, int(math.ceil(q / 100.0 * a.size)) - 1))
    return float(a[k])


def summary_us(xs_s: Sequence[float] | np.ndarray) -> dict[str, float | int]:
    """p50, p99, max, min, mean [µs] and count n of durations ``xs_s`` [s] (NaNs ignored)."""
    a = np.asarray(xs_s, dtype=float)
    a = a[np.isfinite(a)] * 1e6
    if a.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan, "min": math.nan,
                "mean": math.nan}
    return {"n": int(a.size), "p50": round(percentile(a, 50), 1),
            "p99": round(percentile(a, 99), 1), "max": round(float(a.max()), 1),
            "min": round(float(a.min()), 1), "mean": round(float(a.mean()), 1)}


@dataclasses.dataclass(frozen=True)
class OffsetFit:
    """The device clock against the host's: t_dev = t_host + a + b·(t_host − t_ref) [s].

    a: offset at t_ref [s]; b: drift (dimensionless; 1e-6 = 1 ppm); t_ref [s, host]; rtt_min
    [s] the smallest round trip used (the offset's error is at most half of it, from path
    asymmetry); windows: how many windows gave a sample; residual [s]: RMS of the windows'
    offsets about the line.
    """

    a: float
    b: float
    t_ref: float
    rtt_min: float
    windows: int
    residual: float

    def offset_at(self, t_host: float | np.ndarray) -> Any:
        """θ(t_host) = t_dev − t_host [s]."""
        return self.a + self.b * (np.asarray(t_host) - self.t_ref)

    def to_host(self, t_dev: float | np.ndarray) -> Any:
        """The host time [s] of a device time: solves t_dev = t_h + a + b·(t_h − t_ref)."""
        return (np.asarray(t_dev, dtype=float) - self.a + self.b * self.t_ref) / (1.0 + self.b)


ZERO_OFFSET = OffsetFit(0.0, 0.0, 0.0, math.nan, 0, 0.0)


def estimate_offset(t_send: Sequence[float] | np.ndarray, t_dev: Sequence[float] | np.ndarray,
                    t_recv: Sequence[float] | np.ndarray, window_s: float = 5.0) -> OffsetFit:
    """NTP-style offset (and drift) of the device clock from ping-pong samples.

    t_send, t_recv: host times of each ping's put and its pong's arrival [s]; t_dev: the
    device's time when it echoed [s, device clock] (shapes (K,)). In each ``window_s`` of host
    time the sample with the smallest round trip is kept (least queueing, so the midpoint
    (t_send + t_recv)/2 is closest to the echo time); θ_i = t_dev − midpoint. One window: θ
    is that sample's; several: least-squares line θ = a + b·(t − t_ref), t_ref the mean window
    time. Raises ValueError without a usable sample.
    """
    ts, td, tr = (np.asarray(x, dtype=float) for x in (t_send, t_dev, t_recv))
    if not (ts.shape == td.shape == tr.shape) or ts.ndim != 1:
        raise ValueError(f"t_send, t_dev, t_recv: equal 1-D shapes, got {ts.shape}, "
                         f"{td.shape}, {tr.shape}")
    ok = np.isfinite(ts) & np.isfinite(td) & np.isfinite(tr) & (tr >= ts)
    ts, td, tr = ts[ok], td[ok], tr[ok]
    if ts.size == 0:
        raise ValueError("estimate_offset: no finite ping-pong sample with t_recv >= t_send")
    if not window_s > 0:
        raise ValueError(f"window_s = {window_s!r}: must be > 0 s")
    rtt = tr - ts
    mid = 0.5 * (ts + tr)
    win = np.floor((mid - mid.min()) / window_s).astype(np.int64)
    picks = []
    for w in np.unique(win):
        idx = np.flatnonzero(win == w)
        picks.append(idx[np.argmin(rtt[idx])])
    p = np.asarray(picks)
    t_i, th_i = mid[p], td[p] - mid[p]
    t_ref = float(t_i.mean())
    if p.size >= 2 and np.ptp(t_i) > 0:
        b, a = np.polyfit(t_i - t_ref, th_i, 1)
    else:
        b, a = 0.0, float(th_i.mean())
    res = th_i - (a + b * (t_i - t_ref))
    return OffsetFit(float(a), float(b), t_ref, float(rtt[p].min()), int(p.size),
                     float(np.sqrt(np.mean(res ** 2))))


def command_pose(k: int) -> tuple[float, float, float]:
    """The k-th command's (α [rad], β [rad], d [m]): slow circles in tilt, d between its two
    heights (module constants), so that every command changes the chip's counts."""
    ph = 2.0 * math.pi * k / PATTERN_TILT_N
    return (PATTERN_TILT_RAD * math.sin(ph), PATTERN_TILT_RAD * math.cos(ph),
            PATTERN_D0_M + PATTERN_D_M * (k % PATTERN_D_N))


def max_pattern_step(limits_tilt_rate: float, limits_d_rate: float) -> float:
    """The smallest time since the device's previous drive [s] at which the pattern's largest
    step is still within the rate limits (tilt rate [rad/s], d rate [m/s])."""
    tilt_step = PATTERN_TILT_RAD * 2.0 * math.pi / PATTERN_TILT_N
    d_step = PATTERN_D_M
    return max(tilt_step / limits_tilt_rate, d_step / limits_d_rate)


def overhead_ratio(one_way_p50_us: float, rtt_p50_us: float) -> float:
    """One-way p50 [µs] over half the raw round-trip p50 [µs] (NaN if undefined)."""
    if not (math.isfinite(one_way_p50_us) and math.isfinite(rtt_p50_us) and rtt_p50_us > 0):
        return math.nan
    return one_way_p50_us / (0.5 * rtt_p50_us)


def evaluate_goals(r: dict[str, Any]) -> dict[str, Any]:
    """The issue's goals on a result: p99 ≤ 1 ms both directions, overhead ≤ 1.5, and (with
    ``--seconds 600``) max ≤ 3 ms both directions; each True/False (False when NaN)."""
    def le(x: Any, lim: float) -> bool:
        return isinstance(x, int | float) and math.isfinite(x) and x <= lim

    g: dict[str, Any] = {
        "state_p99_le_1000us": le(r["state_latency_us_p99"], GOAL_P99_US),
        "cmd_p99_le_1000us": le(r["cmd_latency_us_p99"], GOAL_P99_US),
        "overhead_ratio_le_1_5": le(r["overhead_ratio"], GOAL_OVERHEAD),
        "state_max_le_3000us": le(r["state_latency_us_max"], GOAL_MAX_US),
        "cmd_max_le_3000us": le(r["cmd_latency_us_max"], GOAL_MAX_US),
        "max_goal_run_long_enough": r["seconds"] >= GOAL_MAX_SECONDS * 0.99,
    }
    g["all_met"] = all(g[k] for k in ("state_p99_le_1000us", "cmd_p99_le_1000us",
                                      "overhead_ratio_le_1_5", "state_max_le_3000us",
                                      "cmd_max_le_3000us"))
    return g


HEADLINE = ("state_latency_us_p50", "state_latency_us_p99", "state_latency_us_max",
            "cmd_latency_us_p50", "cmd_latency_us_p99", "cmd_latency_us_max",
            "zenoh_rtt_us_p50", "zenoh_rtt_us_p99", "overhead_ratio")


def best_of(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The best of several results (the smallest of max(state p99, command p99); NaN last),
    with ``repeat``, ``runs`` (every run's headline figures) and ``spread`` ([min, max] of
    each headline figure over the runs)."""
    if not runs:
        raise ValueError("best_of: no runs")

    def worse_p99(r: dict[str, Any]) -> float:
        v = max(r["state_latency_us_p99"], r["cmd_latency_us_p99"])
        return v if math.isfinite(v) else math.inf

    chosen = min(runs, key=worse_p99)  # (inside dict(), mypy infers min's type from dict's)
    best = dict(chosen)
    best["repeat"] = len(runs)
    best["runs"] = [{k: r[k] for k in HEADLINE} for r in runs]
    best["spread"] = {k: [min(r[k] for r in runs), max(r[k] for r in runs)] for k in HEADLINE}
    return best


def pair_by_seq(host_seq: np.ndarray, dev_seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_host, i_dev) of the sequence numbers present in both (each seq once)."""
    hs, hi = np.unique(np.asarray(host_seq, dtype=np.int64), return_index=True)
    ds, di = np.unique(np.asarray(dev_seq, dtype=np.int64), return_index=True)
    _, a, b = np.intersect1d(hs, ds, assume_unique=True, return_indices=True)
    return hi[a], di[b]


def _st(x: np.ndarray) -> dict[str, float | int]:
    s = summary_us(x)
    return {"p50": s["p50"], "p99": s["p99"], "max": s["max"], "n": s["n"]}


def analyse(host: dict[str, np.ndarray], dev: dict[str, np.ndarray], meta: dict[str, Any],
            clock: str, seconds: float, rate_hz: float) -> dict[str, Any]:
    """Pair host and device samples and compute every figure (pure; arrays in seconds).

    host: cmd_seq, cmd_t (t_host), cmd_t_ret (put returned), st_seq, st_t_rx, ping_t_send,
    pong_seq, pong_t_rx, pong_t_dev. dev: the series of :mod:`pi_thimble.latency`.
    clock: "shared" (one clock) or "estimated" (map device times with the ping-pong fit).
    """
    rt = _round_trips(host, clock)

    def h(t_dev: np.ndarray) -> np.ndarray:
        return rt.fit.to_host(t_dev) if clock == "estimated" else np.asarray(t_dev, dtype=float)

    cmd = _commands(host, dev, h)
    st = _states(host, dev, h)
    r = _figures(rt, cmd, st, host)
    r.update({
        "seconds": round(float(seconds), 3), "rate_hz": float(rate_hz),
        "clock": clock,
        "clock_offset_us": round(rt.fit.a * 1e6, 1),
        "clock_drift_ppm": round(rt.fit.b * 1e6, 3),
        "clock_offset_check_us": round(rt.fit_check.a * 1e6, 1),
        "clock_offset_check_bound_us": round(0.5 * rt.fit_check.rtt_min * 1e6, 1),
        "stages_cmd_us": cmd.stages,
        "stages_state_us": st.stages,
    })
    r["goals"] = evaluate_goals(r)
    r["device"] = meta
    return r


@dataclasses.dataclass(frozen=True)
class _RoundTrips:
    """The raw Zenoh round trips: [s], the pings answered, and the clock fits."""

    rtt: np.ndarray
    pongs: int  # pings answered
    pings: int  # pings sent
    fit: OffsetFit  # the one device times are mapped with (zero on a shared clock)
    fit_check: OffsetFit  # the ping-pong fit, estimated either way (a check on a shared clock)


def _round_trips(host: dict[str, np.ndarray], clock: str) -> _RoundTrips:
    ping_sent = host["ping_t_send"]
    pseq = host["pong_seq"].astype(np.int64)
    valid = (pseq >= 0) & (pseq < ping_sent.size)
    pseq = pseq[valid]
    t_send = ping_sent[pseq]
    t_recv = host["pong_t_rx"][valid]
    t_pdev = host["pong_t_dev"][valid]
    rtt = t_recv - t_send
    fit_check = (estimate_offset(t_send, t_pdev, t_recv) if pseq.size
                 else ZERO_OFFSET)
    fit = fit_check if clock == "estimated" else ZERO_OFFSET
    return _RoundTrips(rtt=rtt, pongs=int(pseq.size), pings=int(ping_sent.size), fit=fit,
                       fit_check=fit_check)


@dataclasses.dataclass(frozen=True)
class _Commands:
    """The commands paired by seq: their latency [s] (written ones), flags, and stages."""

    latency: np.ndarray
    applied: int  # paired (the device saw them)
    flags: np.ndarray
    written: np.ndarray  # bool per paired command: its application wrote the chip
    stages: dict[str, dict[str, float | int]]


def _commands(host: dict[str, np.ndarray], dev: dict[str, np.ndarray],
              h: Callable[[np.ndarray], np.ndarray]) -> _Commands:
    """Commands: ``t_host`` → the chip write (device times mapped to the host's by ``h``)."""
    ping_sent = host["ping_t_send"]
    ih, idv = pair_by_seq(host["cmd_seq"], dev["cmd_seq"])
    flags = dev["cmd_flags"][idv].astype(np.int64)
    written = (flags & FLAG_WRITTEN) != 0
    t_host = host["cmd_t"][ih]
    cmd = {k: dev[f"cmd_{k}"][idv] for k in ("t_cb", "t_lock", "t_ik0", "t_ik1", "t_drv",
                                              "t_chip", "t_applied")}
    t_chip_h = h(cmd["t_chip"])
    cmd_lat = (t_chip_h - t_host)[written]
    w = written
    stages = {
        "host_put_call": _st(host["cmd_t_ret"][ih][w] - t_host[w]),
        "host_raw_ping_put_call": _st(host["ping_t_ret"] - ping_sent
                                      if "ping_t_ret" in host else np.zeros(0)),
        "host_stamp_to_device_callback": _st(h(cmd["t_cb"])[w] - t_host[w]),
        "device_callback_to_lock": _st(cmd["t_lock"][w] - cmd["t_cb"][w]),
        "lock_to_ik_start": _st(cmd["t_ik0"][w] - cmd["t_lock"][w]),
        "ik_and_pulse_limits": _st(cmd["t_ik1"][w] - cmd["t_ik0"][w]),
        "ik_end_to_driver_return": _st(cmd["t_drv"][w] - cmd["t_ik1"][w]),
        "chip_stamp_minus_driver_return": _st(cmd["t_chip"][w] - cmd["t_drv"][w]),
        "chip_to_on_command_applied": _st(cmd["t_applied"][w] - cmd["t_chip"][w]),
    }
    return _Commands(latency=cmd_lat, applied=int(ih.size), flags=flags, written=written,
                     stages=stages)


@dataclasses.dataclass(frozen=True)
class _States:
    """The period States paired by seq: their latency [s], counts, and stages."""

    latency: np.ndarray
    received: int  # paired
    expected: int  # published up to the last one the host saw
    gaps: int  # gaps in the host's sequence numbers
    not_period: int  # mode-change States (not counted)
    stages: dict[str, dict[str, float | int]]


def _states(host: dict[str, np.ndarray], dev: dict[str, np.ndarray],
            h: Callable[[np.ndarray], np.ndarray]) -> _States:
    """States: ``t_device`` (the period's ADC sample) → the host link's receive callback."""
    sflags = dev["st_flags"].astype(np.int64)
    period = (sflags & FLAG_PERIOD) != 0
    dseq = dev["st_seq"][period].astype(np.int64)
    jh, jd = pair_by_seq(host["st_seq"], dseq)
    st = {k: dev[f"st_{k}"][period][jd] for k in ("t_device", "t_conv", "t_adc", "t_put",
                                                   "t_put_ret")}
    t_rx = host["st_t_rx"][jh]
    st_lat = t_rx - h(st["t_device"])
    stages = {
        "period_start_to_adc_conversion": _st(st["t_conv"] - st["t_device"]),
        "period_start_to_adc_read_done": _st(st["t_adc"] - st["t_device"]),
        "adc_read_done_to_put": _st(st["t_put"] - st["t_adc"]),
        "device_put_call": _st(st["t_put_ret"] - st["t_put"]),
        "device_put_to_host_callback": _st(t_rx - h(st["t_put"])),
        "adc_conversion_to_host_callback": _st(t_rx - h(st["t_conv"])),
    }
    host_max_seq = int(host["st_seq"].max()) if host["st_seq"].size else -1
    st_expected = int(np.count_nonzero(dseq <= host_max_seq))
    hseq = np.unique(host["st_seq"].astype(np.int64))
    gaps = int(np.count_nonzero(np.diff(hseq) > 1)) if hseq.size > 1 else 0
    return _States(latency=st_lat, received=int(jh.size), expected=st_expected, gaps=gaps,
                   not_period=int(np.count_nonzero(~period)), stages=stages)


def _figures(rt: _RoundTrips, cmd: _Commands, st: _States,
             host: dict[str, np.ndarray]) -> dict[str, Any]:
    """The headline figures, overhead ratios and counts (in the result's key order)."""
    s_state, s_cmd, s_rtt = summary_us(st.latency), summary_us(cmd.latency), summary_us(rt.rtt)
    ratio_state = overhead_ratio(float(s_state["p50"]), float(s_rtt["p50"]))
    ratio_cmd = overhead_ratio(float(s_cmd["p50"]), float(s_rtt["p50"]))
    ratios = [x for x in (ratio_state, ratio_cmd) if math.isfinite(x)]
    n_sent = int(host["cmd_seq"].size)
    flags, written = cmd.flags, cmd.written
    return {
        "state_latency_us_p50": s_state["p50"], "state_latency_us_p99": s_state["p99"],
        "state_latency_us_max": s_state["max"],
        "cmd_latency_us_p50": s_cmd["p50"], "cmd_latency_us_p99": s_cmd["p99"],
        "cmd_latency_us_max": s_cmd["max"],
        "zenoh_rtt_us_p50": s_rtt["p50"], "zenoh_rtt_us_p99": s_rtt["p99"],
        "zenoh_rtt_us_max": s_rtt["max"],
        "zenoh_one_way_us_p50": round(0.5 * float(s_rtt["p50"]), 1),
        "overhead_ratio": round(max(ratios), 3) if ratios else math.nan,
        "state_overhead_ratio": round(ratio_state, 3),
        "cmd_overhead_ratio": round(ratio_cmd, 3),
        "state_samples": s_state["n"], "cmd_samples": s_cmd["n"], "zenoh_rtt_samples": s_rtt["n"],
        "states_expected": st.expected, "states_lost": st.expected - st.received,
        "state_seq_gaps": st.gaps,
        "states_not_period": st.not_period,
        "commands_sent": n_sent, "commands_applied": cmd.applied,
        "commands_lost": n_sent - cmd.applied,
        "commands_not_written": int(np.count_nonzero(~written)),
        "commands_held_back": int(np.count_nonzero((flags & FLAG_HELD) != 0)),
        "commands_pwm_registers_changed": int(np.count_nonzero((flags & FLAG_CHANGED) != 0)),
        "pings_sent": rt.pings, "pongs_received": rt.pongs,
        "pings_lost": rt.pings - rt.pongs,
    }
