"""Where the haptic path's latency goes, per thimble, from a session recording alone.

Only time stamps the messages already carry are used (docs/session.md, "Latency"):

- a State carries ``t_device``: the device loop period's time, taken just before the FSR is
  read (the force sample's time), on the device's monotonic clock;
- the session records each State it used with ``age``: how long it had been on the host when
  the 100 Hz thimble tick used it;
- the Command the same tick sent carries ``t_host``: the host's monotonic time at the send;
- a later State shows the applied platform pose (``alpha, beta, d``); the first one equal to
  a command's pose is where that command took effect.

Stages [ms], each as median / p95 / max over the session:

1. ``sample_to_receive``: device sample → host receive = (t_host − age) − t_device; it also
   holds the tick's own work between reading the State and sending the command (the backward
   mapping and the recording, typically well under 1 ms);
2. ``receive_to_use``: host receive → the control tick that used it (``age``);
3. ``command_to_apply``: command sent → the device period that applied it (the ``t_device``
   of the first State showing the commanded pose) − ``t_host``;
4. ``sample_to_apply``: 1 + 2 + 3 along the path, a force sample to the pose it caused.

Stages 1 and 3 compare two clocks. On one machine (emulated thimbles, ``demo``) both are
CLOCK_MONOTONIC and the figures are absolute. Against a device with its own clock their
offset is unknown: then 1 and 3 are given relative to their own minimum (the spread above the
fastest sample; ``clock`` says "separate"), while 4, where the offset cancels, stays absolute.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

STAGES = ("sample_to_receive", "receive_to_use", "command_to_apply", "sample_to_apply")
_POSE_TOL = 1e-5  # [rad, m]: a float32 round trip of the same pose


def _stats(x: np.ndarray) -> dict[str, float] | None:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    return {"median_ms": round(float(np.median(x)) * 1e3, 3),
            "p95_ms": round(float(np.percentile(x, 95)) * 1e3, 3),
            "max_ms": round(float(np.max(x)) * 1e3, 3), "n": int(x.size)}


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def thimble_stages(states: list[tuple[float, dict]], commands: list[tuple[float, dict]]
                   ) -> dict[str, Any]:
    """The stages of one thimble from its recorded /state and /command messages."""
    cmd_by_t = {round(t, 6): m for t, m in commands}
    recv, age, t_dev_used = [], [], []
    for t, s in states:
        c = cmd_by_t.get(round(t, 6))
        a = _num(s.get("age"))
        if c is None or not math.isfinite(a) or s.get("feedback_lost"):
            continue
        recv.append(_num(c.get("t_host")) - a - _num(s.get("t_device")))
        age.append(a)
        t_dev_used.append(_num(s.get("t_device")))
    # command → the first later state (device time) that shows its pose
    st_t = np.array([_num(s.get("t_device")) for _, s in states])
    st_pose = np.array([[_num(s.get(k)) for k in ("alpha", "beta", "d")] for _, s in states]) \
        if states else np.zeros((0, 3))
    order = np.argsort(st_t) if st_t.size else st_t.astype(int)
    st_t, st_pose = st_t[order], st_pose[order]
    apply = []
    prev_pose = None
    for _, c in commands:
        pose = np.array([_num(c.get(k)) for k in ("alpha", "beta", "d")])
        th = _num(c.get("t_host"))
        if prev_pose is not None and np.allclose(pose, prev_pose, atol=_POSE_TOL):
            continue  # an unchanged pose: nothing to see it by
        prev_pose = pose
        # states sampled after the send (on a shared clock), showing this pose
        if not st_t.size or not math.isfinite(th):
            continue
        i0 = int(np.searchsorted(st_t, th))
        match = np.nonzero(np.all(np.abs(st_pose[i0:i0 + 20] - pose) <= _POSE_TOL, axis=1))[0]
        if match.size:
            apply.append(st_t[i0 + match[0]] - th)
    recv_a, age_a, apply_a = np.array(recv), np.array(age), np.array(apply)
    shared = bool(recv_a.size and -1e-3 <= np.median(recv_a) <= 1.0)
    out: dict[str, Any] = {"clock": "shared" if shared else "separate"}
    if not shared:  # offset unknown: spread above the fastest
        if recv_a.size:
            recv_a = recv_a - np.min(recv_a)
        if apply_a.size:
            apply_a = apply_a - np.min(apply_a)
    out["sample_to_receive"] = _stats(recv_a)
    out["receive_to_use"] = _stats(age_a)
    out["command_to_apply"] = _stats(apply_a)
    total = None
    if recv_a.size and apply_a.size and age_a.size:
        if shared:
            tot = np.median(recv_a) + np.median(age_a) + np.median(apply_a)
        else:  # the offsets cancel in the sum of the raw medians
            raw_r = np.array(recv)
            raw_a = np.array(apply)
            tot = np.median(raw_r) + np.median(age_a) + np.median(raw_a)
        total = {"median_ms": round(float(tot) * 1e3, 3)}
    out["sample_to_apply"] = total
    return out


def latency_stages(rec: dict[str, list[tuple[float, dict]]]) -> dict[str, Any]:
    """{thimble name: stages} for every thimble with both /state and /command channels."""
    names = sorted({c.split("/")[2] for c in rec if c.startswith("/thimble/")
                    and c.count("/") == 3})
    return {n: thimble_stages(rec.get(f"/thimble/{n}/state", []),
                              rec.get(f"/thimble/{n}/command", []))
            for n in names if rec.get(f"/thimble/{n}/state") and rec.get(f"/thimble/{n}/command")}


def format_stages(lat: dict[str, Any]) -> list[str]:
    """Lines for a summary: one per thimble, the medians (p95) of each stage."""
    lines = []
    for name, st in lat.items():
        parts = []
        for k in STAGES:
            s = st.get(k)
            if not s:
                parts.append(f"{k.replace('_', ' ')} -")
            elif "p95_ms" in s:
                parts.append(f"{k.replace('_', ' ')} {s['median_ms']:.2f} "
                             f"(p95 {s['p95_ms']:.2f})")
            else:
                parts.append(f"{k.replace('_', ' ')} {s['median_ms']:.2f}")
        clock = "" if st.get("clock") == "shared" else " [separate clocks: stages 1, 3 " \
            "relative to their minimum]"
        lines.append(f"{name}: " + ", ".join(parts) + " ms" + clock)
    return lines
