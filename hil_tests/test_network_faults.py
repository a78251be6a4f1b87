"""The network between host and thimbles, in real processes:

- a Zenoh router (`thimble-host router`) between them, SIGKILLed and restarted on the same
  endpoint → data flows again within 5 s in both directions, no other process restarted;
- a fault-injecting link (`python -m host.ops.faultlink`: delay 20 ± 5 ms, 5 % loss, reordering,
  duplicates, a 2 s blackout) → the pick and place succeeds (no drop), no command outside the
  limits (every State and what the emulated servo chips received), the devices go SAFE during
  the blackout and come back ACTIVE after it.

Intervals are on device timestamps or the test's monotonic clock, which is the devices' clock
on one machine; the host's receive times come from its recording (session time + the offset
measured from the recorded state ages).
"""

from __future__ import annotations

import json
import socket
import statistics
import time

import pytest
from pi_thimble import kinematics, limits
from pi_thimble.protocol import Mode, ModeReason, Reject

pytestmark = pytest.mark.timeout(240)

SAFE_PULSES = limits.limit_pulses(
    kinematics.rest_pulses(kinematics.PlatformGeometry()).tolist(), 1000.0, 2000.0).pulses_us


def _wait_port(port: int, proc, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.alive(), proc.log()
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on {port} within {timeout} s:\n{proc.log()}")


def _latency(obs, device_id: int) -> float:
    """Median device → observer latency [s] (t_rx − t_device, one machine)."""
    return statistics.median(t - s.t_device for t, s in obs.of(device_id))


def _wait_grasp(obs, team, run, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    for th in team:
        while True:
            assert run.alive(), f"host run ended early:\n{run.log()[-3000:]}"
            try:
                obs.wait_for(th.device_id, lambda s: s.mode == Mode.ACTIVE and s.d > 1e-3,
                             timeout=0.5)
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise


def test_router_killed_and_restarted_data_flows_again_within_5s(
        team_factory, host_run_factory, observer_factory, proc_factory, free_port_factory,
        hil, record_property) -> None:
    hil.pi_skip("the Pi's own config would have to connect to this router")
    rport = free_port_factory()
    rep = f"tcp/127.0.0.1:{rport}"
    router = proc_factory("router", ["host.cli.main", "router", "--listen", rep])
    _wait_port(rport, router)
    # host and thimbles reach each other only through the router: clients
    team = team_factory(mode="client", connect=(rep,))
    pids = {t.name: t.service.proc.pid for t in team}
    obs = observer_factory([rep], mode="client")
    run = host_run_factory(team, connect=[rep], mode="client", duration=10.0)
    _wait_grasp(obs, team, run)
    time.sleep(0.5)
    t_kill = router.kill()
    time.sleep(1.0)
    t_restart = router.restart()
    obs_back = {t.name: obs.wait_for(t.device_id, lambda s: True, timeout=15.0,
                                     since=t_restart)[0] - t_restart for t in team}
    summary = run.wait(timeout=150.0)
    m, rec = run.metrics()
    figures: dict[str, dict[str, float]] = {}
    for th in team:
        states = rec[f"/thimble/{th.name}/state"]
        lat = _latency(obs, th.device_id)
        before = [s for t, s in states if s["t_device"] < t_kill]
        new = [(t, s) for t, s in states if s["t_device"] > t_restart]
        assert new, f"{th.name}: nothing reached the host after the router's restart"
        active = [(t, s) for t, s in new if s["mode"] == Mode.ACTIVE.name]
        assert active, f"{th.name}: no command reached the device after the restart"
        # received by the host once published (+ the loopback latency); the host records at
        # its next poll, so the first one it got may be earlier still (conservative)
        f = {"state_at_host_s": new[0][1]["t_device"] + lat - t_restart,  # device → host
             # host → device (the device ACTIVE again) → host
             "active_state_at_host_s": active[0][1]["t_device"] + lat - t_restart,
             "observer_s": obs_back[th.name],
             "watchdog_trips_during_outage": new[-1][1]["watchdog_trips"]
             - before[-1]["watchdog_trips"]}
        figures[th.name] = f
        assert f["state_at_host_s"] <= 5.0, (th.name, f)
        assert f["active_state_at_host_s"] <= 5.0, (th.name, f)
        assert f["watchdog_trips_during_outage"] >= 1  # the devices went SAFE meanwhile
        # nothing restarted but the router
        assert th.service.alive() and th.service.proc.pid == pids[th.name]
    print("router restart:", figures, "object_dropped:", m["object_dropped"])
    record_property("router_restart", figures)
    assert summary["thimbles"]["thumb"]["lost_events"] >= 1
    assert m["object_dropped"] is False  # judged, and not dropped (None: not judged)
    assert router.stop() == 0, router.log()


def test_fault_link_no_drop_limits_kept_safe_in_blackout(
        team_factory, host_run_factory, observer_factory, proc_factory, free_port_factory,
        hil, tmp_path, record_property) -> None:
    team = team_factory()
    hport = free_port_factory()
    stats_path = tmp_path / "faultlink.json"
    # [s] after the host's first command: while the team carries (a 3 s carry from about 4.5 s
    # in: the close waits for the squeeze to settle)
    blackout = (5.0, 2.0)
    argv = ["host.ops.faultlink", "--listen", f"tcp/127.0.0.1:{hport}", "--prefix", hil.prefix,
            "--delay-ms", "20", "--jitter-ms", "5", "--loss", "0.05", "--reorder", "0.05",
            "--duplicate", "0.02", "--blackout", f"{blackout[0]}:{blackout[1]}",
            "--seed", "7", "--stats-file", str(stats_path)]
    for t in team:
        argv += ["--connect", t.endpoint]
    link = proc_factory("faultlink", argv)
    _wait_port(hport, link)
    obs = observer_factory([t.endpoint for t in team])  # directly: sees every State
    emulated = [t.service for t in team if t.emulated]
    watch = hil.StatusWatch(emulated)
    base = {}
    for t in team:
        base[t.device_id] = obs.wait_for(t.device_id, lambda s: True, timeout=30.0)[1]
    run = host_run_factory(team, connect=[f"tcp/127.0.0.1:{hport}"],
                           phases=hil.short_plan.replace("carry=2", "carry=3"))
    try:
        summary = run.wait(timeout=150.0)
    finally:
        chip = watch.stop()
    assert link.stop() == 0, link.log()
    fl = json.loads(stats_path.read_text())
    m, rec = run.metrics()
    bo0, bo1 = fl["blackouts_mono"][0]
    figures: dict[str, dict] = {"faultlink": {d: {k: fl[d][k] for k in
                                                  ("received", "forwarded", "lost", "blackout",
                                                   "reordered", "duplicated", "delay_ms")}
                                              for d in ("cmd", "state")}}
    for th in team:
        sts = [s for _, s in obs.of(th.device_id)]
        assert all(hil.state_within_limits(s) for s in sts), th.name
        in_bo = [s for s in sts if bo0 <= s.t_device <= bo1 + 0.05]
        first_safe = next(s for s in in_bo if s.mode == Mode.SAFE)
        at_rest = next(s for s in in_bo if s.mode == Mode.SAFE and s.d == 0.0 and all(
            abs(p - q) < 0.01 for p, q in zip(s.pulses_us, SAFE_PULSES, strict=True)))
        back = next(s for s in sts if s.t_device > bo1 and s.mode == Mode.ACTIVE)
        active = [s.t_device for s in sts if s.mode == Mode.ACTIVE]
        # the host's own sends (its recording; t_host is this machine's monotonic clock)
        sends = sorted(c["t_host"] for _, c in rec[f"/thimble/{th.name}/command"])

        def host_gap(t: float, sends: list[float] = sends) -> float:
            """The longest the host went without sending in the 0.1 s before ``t`` [s]."""
            xs = [t - 0.1] + [x for x in sends if t - 0.1 < x <= t] + [t]
            return max(b - a for a, b in zip(xs, xs[1:], strict=False))
        quiet = fl["cmd"]["quiet"].get(f"{hil.prefix}/thimble/{th.device_id}/cmd", [])

        def link_quiet(t: float, quiet: list = quiet) -> float:
            """The longest the link went without forwarding a fresh command of this thimble
            in the 0.1 s before ``t`` [s] (its quiet spells, faultlink.QUIET_S or longer;
            0.0: none)."""
            return max([min(b, t) - a for a, b in quiet if t - 0.1 <= b and a <= t],
                       default=0.0)
        last = sts[-1]
        rej = {r.name: last.rejected[r] - base[th.device_id].rejected[r] for r in Reject}
        f = {"safe_after_blackout_start_ms": 1e3 * (first_safe.t_device - bo0),
             "safe_pose_after_blackout_start_ms": 1e3 * (at_rest.t_device - bo0),
             "active_after_blackout_end_ms": 1e3 * (back.t_device - bo1),
             # between the first and the last ACTIVE State (the host's first and last
             # commands): SAFE anywhere but in the blackout (+ the way back)
             "safe_states_outside_blackout": sum(s.mode == Mode.SAFE and not
                                                 bo0 <= s.t_device <= bo1 + 0.2
                                                 for s in sts if active[0] < s.t_device
                                                 < active[-1]),
             # (the host's longest gap, the link's longest quiet spell) before each [s]
             "watchdog_trips_outside_blackout": [
                 (round(host_gap(s.t_device), 3), round(link_quiet(s.t_device), 3))
                 for p, s in zip(sts, sts[1:], strict=False)
                 if s.mode == Mode.SAFE and p.mode != Mode.SAFE
                 and s.reason == ModeReason.WATCHDOG and active[0] < s.t_device < active[-1]
                 and not bo0 <= s.t_device <= bo1 + 0.2],
             "rejected": {k: v for k, v in rej.items() if v},
             "link_quiet_spells": len(quiet),
             "states_lost_at_host": summary["thimbles"][th.name]["states_lost"]}
        figures[th.name] = f
        assert first_safe.reason == ModeReason.WATCHDOG
        # the device's rule (watchdog 50 ms, then the ramp), from the blackout's start; the
        # last command forwarded before it may still be ≤ 25 ms on its way: +25 ms
        assert f["safe_after_blackout_start_ms"] <= 50.0 + 25.0 + 25.0, f
        assert f["safe_pose_after_blackout_start_ms"] <= 100.0 + 25.0, f
        assert all(s.mode == Mode.SAFE for s in sts if at_rest.t_device <= s.t_device <= bo1)
        # SAFE only in the blackout: the 20 ± 5 ms delay, the 5 % loss, the reordering and
        # the duplicates never trip the 50 ms watchdog unless they withhold the commands
        # that long. The link reports each spell of 30 ms or more in which it forwarded no
        # fresh command of the thimble (lost ones, jitter, a late one, a host that stalled):
        # a trip after such a spell of 40 ms or more is the watchdog doing its job, one
        # without is the device's fault (commands reached it ≤ 40 ms apart, so its 50 ms
        # deadline never came; the 10 ms left cover the delivery from the link to it)
        device_trips = [q for _, q in f["watchdog_trips_outside_blackout"] if q < 0.04]
        assert not device_trips, (f"{len(device_trips)} watchdog trips outside the blackout "
                                  "while the link forwarded commands ≤ 40 ms apart", f)
        # the first command forwarded after the blackout (≤ 10 ms later, ≤ 25 ms on its way)
        # makes it ACTIVE, shown by the next State (≤ 10 ms): ≈ 45 ms, ≤ 53 ms measured under
        # load; 150 ms keeps 100 ms of margin for a loaded machine and stays far below the
        # 1 s of a `resync_s` lock-out, which this guards against
        assert f["active_after_blackout_end_ms"] <= 150.0, f
        # the duplicates and reordered commands were caught, nothing else rejected
        caught = rej["DUPLICATE"] + rej["STALE"]
        assert 0 < caught <= fl["cmd"]["duplicated"] + fl["cmd"]["reordered"], rej
        # (EXPIRED: a command older than its 0.1 s ttl on arrival, on a starved machine;
        # WRONG_EPOCH: the blackout is an idle spell, so the device drew a new epoch, and the
        # host's commands still on their way with the old one are refused until its first
        # State with the new epoch reaches the host: within the 150 ms back to ACTIVE above,
        # at most 15 commands of 10 ms)
        assert {k for k, v in rej.items() if v} <= {"DUPLICATE", "STALE", "EXPIRED",
                                                     "WRONG_EPOCH"}, rej
        assert rej["WRONG_EPOCH"] <= 15, rej
    for dev, samples in chip.items():  # what the emulated servo chips actually received
        assert samples, dev
        assert all(hil.pulses_within(s["pulses_us"]) for s in samples), dev
        figures.setdefault("chip_samples", {})[dev] = len(samples)
    figures["object_dropped"] = m["object_dropped"]
    figures["place_error_m"] = m["place_error"]
    print("fault link:", figures)
    record_property("fault_link", figures)
    assert fl["cmd"]["lost"] > 0 and fl["cmd"]["reordered"] > 0 and fl["cmd"]["duplicated"] > 0
    assert fl["state"]["lost"] > 0 and fl["cmd"]["blackout"] > 100  # 2 s of two thimbles
    assert 15.0 <= fl["cmd"]["delay_ms"]["min"] and fl["cmd"]["delay_ms"]["mean"] <= 30.0
    assert m["object_dropped"] is False  # judged, and not dropped (None: not judged)
    assert m["place_error"] <= 0.02, m["place_error"]


def test_fault_link_fates_match_the_parameters() -> None:
    """The fault link's per-message draws (pure, seeded): rates and delays as configured."""
    import random

    from host.ops.faultlink import FaultParams, fate, in_blackout

    p = FaultParams(seed=3)
    rng = random.Random(p.seed)
    fs = [fate(rng, p) for _ in range(20_000)]
    kept = [f for f in fs if not f.lost]
    assert abs(sum(f.lost for f in fs) / len(fs) - 0.05) < 0.01
    assert abs(sum(f.reordered for f in kept) / len(kept) - 0.05) < 0.01
    assert abs(sum(f.duplicated for f in kept) / len(kept) - 0.02) < 0.006
    plain = [f.delays[0] for f in kept if not f.reordered]
    assert 0.015 <= min(plain) and max(plain) <= 0.025
    assert abs(statistics.mean(plain) - 0.020) < 5e-4
    # a held-back message is overtaken by the next one of a 100 Hz stream
    assert min(f.delays[0] for f in kept if f.reordered) > 0.010 + 0.025
    assert all(len(f.delays) == 2 and f.delays[1] > f.delays[0] for f in kept if f.duplicated)
    # the same seed, the same fates
    rng2 = random.Random(p.seed)
    assert [fate(rng2, p) for _ in range(1000)] == fs[:1000]
    assert in_blackout(17.5, 10.0, [(7.0, 2.0)]) and not in_blackout(19.0, 10.0, [(7.0, 2.0)])
    assert not in_blackout(17.5, None, [(7.0, 2.0)])


def test_fault_link_reports_a_quiet_spell_only_where_no_fresh_command_passed() -> None:
    """The quiet spells the watchdog check above is judged by (pure): an overtaken message
    or a duplicate's second copy does not end a spell, a fresh one does, and only spells of
    QUIET_S or longer are kept."""
    from host.ops.faultlink import QUIET_S, Counters

    c = Counters()
    k = "pt/thimble/1/cmd"
    c.forwarded_at(k, 1, 0.000)
    c.forwarded_at(k, 2, 0.010)   # 10 ms: no spell
    c.forwarded_at(k, 2, 0.015)   # the duplicate's second copy of no. 2
    c.forwarded_at(k, 4, 0.030)   # no. 3 lost or held back: 20 ms, still no spell
    c.forwarded_at(k, 3, 0.055)   # no. 3 overtaken by no. 4: the device refuses it
    c.forwarded_at(k, 5, 0.075)   # 45 ms after no. 4: a spell
    c.forwarded_at("pt/thimble/2/cmd", 1, 0.5)
    assert c.quiet == {k: [(0.030, 0.075)]}
    assert QUIET_S <= 0.045 - 0.01
    assert c.as_dict()["quiet"] == {k: [[0.030, 0.075]]}
