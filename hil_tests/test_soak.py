"""A soak of the whole system in real processes.

Two device services and `thimble-host run` (the scripted pick and place, then at rest) for
the pick and place and a steady window after it, nothing injected. Measured:
- the resident memory (psutil RSS) of every process, sampled every ``SAMPLE_S``: over the
  steady window after the warm-up, its growth rate (the Theil-Sen slope: the median of the
  slopes between every two samples, so a single allocator step does not count as a trend)
  stays below ``MAX_GROWTH_KB_S`` per process;
- no message lost: no State sequence gap at the host (its clients' counters), and every
  command the host sent was applied or rejected on the device (the device's own counters:
  "commands applied" in its exit log, ``rejected`` in its last State).

`make soak` runs it (CI after `make test`; `make test` leaves it out for its length) with
``THIMBLE_SOAK_S=300``; without it the window is 30 s. What a 30 s window still proves: a leak
per control tick or per message (1000 ticks/s in the host; 100 States and 100 commands/s per
thimble) of more than about 20 bytes a tick in the host or 100 bytes a message in a device
exceeds the 20 KB/s bound within it (measured 1.7-2.0 KB/s for every process, on a machine
loaded to 9); slower leaks need the long window.
"""

from __future__ import annotations

import os
import statistics
import time

import psutil
import pytest
from pi_thimble.protocol import Reject

#: the steady window [s] (`make soak`: THIMBLE_SOAK_S=300)
WINDOW_S = float(os.environ.get("THIMBLE_SOAK_S", "30"))
#: the scripted pick and place (docs/session.md: 2 + 3 + 2 + 3 + 2 + 1.5 s); the steady
#: window starts ``SETTLE_S`` after the thimbles' last asked force (the release), an event
#: in their States, so a host slower than real time only delays it
SCRIPT_S, SETTLE_S = 13.5, 2.0
SOAK_S = SCRIPT_S + SETTLE_S + WINDOW_S + 3.0  # session time [s]
SAMPLE_S = 0.5
#: RSS growth rate bound over the steady window [KB/s] (measured 1.7-2.0 KB/s; the old
#: bound, 5 MB over 80 s, let 60 KB/s through)
MAX_GROWTH_KB_S = 20.0
LOSS_STARVED = 0.002  # loss allowed only when the host could not keep up with real time


def theil_sen_slope(xs: list[tuple[float, float]]) -> float:
    """Median of the pairwise slopes (y2 - y1) / (t2 - t1) of (t, y) samples."""
    slopes = [(b[1] - a[1]) / (b[0] - a[0]) for i, a in enumerate(xs) for b in xs[i + 1:]
              if b[0] > a[0]]
    return statistics.median(slopes)


#: the session is paced to wall time: on a loaded machine (real-time factor 0.2) it takes
#: five times its length
pytestmark = [pytest.mark.timeout(120 + 6 * SOAK_S), pytest.mark.soak]


def test_soak_memory_flat_no_message_lost(team_factory, host_run_factory, observer_factory,
                                          hil, record_property) -> None:
    team = team_factory()
    obs = observer_factory([t.endpoint for t in team])
    run = host_run_factory(team, duration=SOAK_S, record=False, phases=None)
    procs = {"host": psutil.Process(run.proc.pid)}
    for t in team:
        if t.emulated:
            procs[t.name] = psutil.Process(t.service.proc.pid)
    rss: dict[str, list[tuple[float, float]]] = {k: [] for k in procs}
    while run.alive():
        now = time.monotonic()
        for k, p in procs.items():
            try:
                rss[k].append((now, p.memory_info().rss / 2**20))
            except psutil.NoSuchProcess:
                pass
        time.sleep(SAMPLE_S)
    summary = run.wait(timeout=60.0)
    last = {t.device_id: obs.of(t.device_id)[-1][1] for t in team}
    first = {t.device_id: obs.of(t.device_id)[0][1] for t in team}
    applied = {}
    for t in team:
        if t.emulated:
            t.service.stop()
            applied[t.name] = t.service.applied_commands()
    # the release: the last State of any thimble with a force asked (monotonic, one clock)
    asked = [t for th in team for t, st in obs.of(th.device_id) if st.force_target > 0.1]
    assert asked, "no thimble was ever asked for a force: no pick and place"
    t0 = max(asked) + SETTLE_S
    growth = {}
    for k, xs in rss.items():
        w = [(ts, m) for ts, m in xs if t0 <= ts <= xs[-1][0] - SAMPLE_S]
        # the window is really there: samples over at least 80 % of it
        assert len(w) >= 10 and w[-1][0] - w[0][0] >= 0.8 * WINDOW_S, \
            (k, f"{w[-1][0] - w[0][0] if w else 0:.1f} s of steady window", xs)
        growth[k] = 1024.0 * theil_sen_slope(w)  # [KB/s]
    figures = {"rss_mb_at_window_start": {k: round(statistics.median(
                   [m for ts, m in xs if ts >= t0][:5]), 1) for k, xs in rss.items()},
               "rss_growth_kb_s": {k: round(v, 2) for k, v in growth.items()},
               "window_s": WINDOW_S,
               "wall_s": summary["wall_s"], "realtime_factor": summary["realtime_factor"]}
    for t in team:
        th = summary["thimbles"][t.name]
        rej = sum(last[t.device_id].rejected[r] - first[t.device_id].rejected[r]
                  for r in Reject)
        figures[t.name] = {"states_received": th["states_received"],
                           "states_lost": th["states_lost"],
                           "commands_sent": th["commands_sent"],
                           "commands_applied": applied.get(t.name), "rejected": rej}
    print("soak:", figures)
    record_property("soak", figures)
    for k, g in growth.items():
        assert g <= MAX_GROWTH_KB_S, (f"{k}: RSS grows {g:.1f} KB/s over the steady window "
                                      f"(bound {MAX_GROWTH_KB_S} KB/s)", figures)
    # nothing is injected: no loss while the host kept up with real time. Streams use
    # congestion control DROP (docs/architecture.md): on a starved machine (the host's 1 kHz loop
    # lagging) a few samples may be dropped by design — then at most LOSS_STARVED of them.
    kept_up = summary["realtime_factor"] >= 0.97
    for t in team:
        f = figures[t.name]
        assert f["states_received"] > 50 * SOAK_S
        budget = 0 if kept_up else LOSS_STARVED * f["states_received"]
        assert f["states_lost"] <= budget, (f, summary["realtime_factor"])
        if t.emulated:
            assert f["commands_applied"] is not None
            lost = f["commands_sent"] - f["commands_applied"] - f["rejected"]
            assert 0 <= lost <= (0 if kept_up else LOSS_STARVED * f["commands_sent"]), \
                (f, summary["realtime_factor"])
