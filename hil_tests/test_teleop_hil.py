"""In real processes: the host (`thimble-host run`, MuJoCo team) and the thimbles'
device services, loopback only, a free port each.

- the whole pick and place succeeds (the host's own metrics of its recording);
- the host SIGKILLed while the team holds the object → every device SAFE at the safe pose
  within 100 ms (the devices' own State stream, device timestamps);
- a device SIGKILLed and restarted on the same endpoint → the host keeps the grasp, marks the
  feedback lost, and has the feedback back within 2 s of the device's restart, without being
  restarted.

The device timestamps (t_device) are CLOCK_MONOTONIC of the device; on the emulator it is the
test's own ``time.monotonic`` (one machine), so a kill instant taken in the test is on the
same clock and the scheduling of the test process does not enter the measured intervals.
"""

from __future__ import annotations

import time

import pytest
from pi_thimble import kinematics, limits
from pi_thimble.protocol import Mode, ModeReason

pytestmark = pytest.mark.timeout(240)

SAFE_PULSES = limits.limit_pulses(
    kinematics.rest_pulses(kinematics.PlatformGeometry()).tolist(), 1000.0, 2000.0).pulses_us
PRESSING_M = 1e-3  # applied d above this: the thimble renders the grasp [m]


def at_safe_pose(st) -> bool:
    return st.d == 0.0 and st.alpha == 0.0 and st.beta == 0.0 and all(
        abs(p - q) < 0.01 for p, q in zip(st.pulses_us, SAFE_PULSES, strict=True))


def wait_grasp(obs, team, run, timeout: float = 60.0) -> float:
    """Wait until every thimble of the team presses (the grasp is rendered); returns then."""
    deadline = time.monotonic() + timeout
    for th in team:
        while True:
            assert run.alive(), f"host run ended early:\n{run.log()[-3000:]}"
            try:
                obs.wait_for(th.device_id, lambda s: s.mode == Mode.ACTIVE and s.d > PRESSING_M,
                             timeout=0.5)
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise
    return time.monotonic()


def test_pick_and_place_end_to_end(team_factory, host_run_factory, hil,
                                   record_property) -> None:
    team = team_factory()
    run = host_run_factory(team)  # the whole scripted pick and place (SHORT_PLAN)
    summary = run.wait(timeout=150.0)
    m, rec = run.metrics()
    obj = hil.object_outcome(rec)  # the box's own track against the documented plan
    figures = {"object_dropped": m["object_dropped"], "place_error_m": m["place_error"],
               "object": obj, "internal_force_mean_n": m.get("internal_force_mean"),
               "realtime_factor": summary["realtime_factor"],
               "states_lost": {n: t.get("states_lost") for n, t in summary["thimbles"].items()},
               "feedback_lost": summary["feedback_lost"]}
    print("e2e:", figures)
    record_property("e2e", figures)
    # both thimbles commanded at 100 Hz through the session (1900 sent in a 9.7 s run)
    assert summary["thimble_commands_sent"] > 0.8 * 2 * 100 * summary["t_end_s"], summary
    for name, th in summary["thimbles"].items():
        assert th["ever_received"] and th["states_received"] > 1000, (name, th)
    assert m["object_dropped"] is False, figures  # judged (None: not judged) and not dropped
    # independently of the metrics: lifted, carried without sagging, placed within the (iv)
    # goal of 1 cm from where the plan puts it
    assert obj["lift_m"] >= 0.75 * hil.planned_lift_m, obj
    assert obj["carry_sag_m"] <= 0.03, obj
    assert obj["place_error_m"] <= 0.01, obj
    assert m["place_error"] <= 0.01, m["place_error"]  # the (iv) goal [m]


def test_host_sigkill_every_device_safe_within_100ms(team_factory, host_run_factory,
                                                      observer_factory,
                                                      record_property) -> None:
    team = team_factory()
    obs = observer_factory([t.endpoint for t in team])
    run = host_run_factory(team, duration=30.0, record=False)
    wait_grasp(obs, team, run)
    time.sleep(1.0)  # into the lift: the team holds the object up
    before = {t.device_id: obs.of(t.device_id) for t in team}
    t_kill = run.kill()
    for th in team:  # synchronised on the event: each device's State at the safe pose
        obs.wait_for(th.device_id, lambda s: s.mode == Mode.SAFE and at_safe_pose(s),
                     timeout=5.0, since=t_kill)
    figures: dict[str, dict[str, float]] = {}
    for th in team:
        last_rx, last = before[th.device_id][-1]
        assert last.mode == Mode.ACTIVE and last.d > PRESSING_M, (th.name, last)
        after = [st for _, st in obs.of(th.device_id) if st.seq > last.seq]
        first_safe = next(st for st in after if st.mode == Mode.SAFE)
        at_rest = next(st for st in after if st.mode == Mode.SAFE and at_safe_pose(st))
        # the kill instant on the device's clock: the test's own on one machine; on a Pi the
        # device time of the last State seen before the kill (earlier: conservative)
        t_ref = t_kill if th.emulated else last.t_device
        f = {"safe_ms": 1e3 * (first_safe.t_device - t_ref),
             "safe_pose_ms": 1e3 * (at_rest.t_device - t_ref),
             "last_state_before_kill_ms": 1e3 * (t_kill - last.t_device) if th.emulated
             else float("nan"),
             "safe_from_last_state_ms": 1e3 * (at_rest.t_device - last.t_device)}
        figures[th.name] = f
        assert first_safe.reason == ModeReason.WATCHDOG, first_safe
        assert all(st.mode == Mode.SAFE for st in after if st.t_device >= at_rest.t_device)
        # the rule's 100 ms; expected ≈ 80 ms (watchdog 50 + ramp 20 + one 10 ms period), so
        # ~20 ms of margin: this test runs in `make test`'s real-time group, which nothing else
        # preempts (conftest.py)
        assert f["safe_ms"] <= 100.0, (th.name, f)
        assert f["safe_pose_ms"] <= 100.0, (th.name, f)
        if th.emulated:  # and the emulated platform physically back at rest soon after
            svc = th.service
            deadline = time.monotonic() + 3.0
            while svc.status()["d"] > 2e-4 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert svc.status()["d"] <= 2e-4
            assert svc.alive()
    print("host SIGKILL:", figures)
    record_property("host_sigkill", figures)


def latency(obs, device_id: int) -> float:
    """Median device → observer latency [s] (t_rx − t_device, one machine): the host's
    receive instant of a State is estimated as its t_device plus this."""
    import statistics

    return statistics.median(t - s.t_device for t, s in obs.of(device_id))


def up_since(t_device: float, seq: int, overruns: int, period: float = 0.01) -> float:
    """When a device's loop started, from one of its States: t_device − (seq + overruns)·T.
    States published on mode changes make it earlier (conservative for "within X of up")."""
    return t_device - (seq + overruns) * period


def test_device_killed_host_keeps_grasp_and_feedback_back_within_2s(
        team_factory, host_run_factory, observer_factory, record_property) -> None:
    team = team_factory()
    victim = next(t for t in team if t.name == "index")
    if not victim.emulated:
        pytest.skip("THIMBLE_HIL=pi: the index thimble is not emulated")
    obs = observer_factory([t.endpoint for t in team])
    run = host_run_factory(team, duration=8.5)
    wait_grasp(obs, team, run)
    time.sleep(0.8)
    t_kill = victim.service.kill()
    time.sleep(1.0)
    t_restart = victim.service.restart()
    summary = run.wait(timeout=150.0)
    m, rec = run.metrics()
    states = rec["/thimble/index/state"]
    new = [(t, s) for t, s in states if s["t_device"] > t_restart]
    assert new, f"no State of the restarted device reached the host:\n{run.log()[-2000:]}"
    s_first = new[0][1]
    seen = obs.of(victim.device_id, since=t_restart)
    seen = [st for _, st in seen if st.t_device > t_restart]
    # the restarted device's first period, from the first States that the host and the
    # observer got from it
    t_up = min([up_since(s_first["t_device"], s_first["seq"], s_first["overruns"])]
               + [up_since(st.t_device, st.seq, st.overruns) for st in seen[:1]])
    # the host had it back once it received that first State: published at its t_device,
    # received one loopback latency later (the host recorded it at its next poll, so the
    # first State it received may be earlier still: conservative)
    t_back = s_first["t_device"] + latency(obs, victim.device_id)
    events = [e for e in summary["events"] if e.get("thimble") == "index"]
    lost_ev = [e for e in events if e["kind"] == "feedback_lost"]
    back_ev = [e for e in events if e["kind"] == "feedback_back"]
    assert lost_ev and back_ev, events
    # feedback marked lost while the device was down (the session's view, its own clock)
    t_lost_s = max(e["t"] for e in lost_ev if e["t"] < new[0][0])
    lost_between = [s["feedback_lost"] for t, s in states
                    if t_lost_s < t and s["t_device"] < t_kill]
    st = rec["/subtask/state"]
    after = [x for t, x in st if t >= t_lost_s
             and x["phase"] in ("lift", "carry", "place")]  # held (not yet opening)
    figures = {"feedback_back_after_device_up_s": t_back - t_up,
               "feedback_back_after_restart_cmd_s": t_back - t_restart,
               "device_up_after_restart_cmd_s": t_up - t_restart,
               "latency_ms": 1e3 * latency(obs, victim.device_id),
               "lost_events": summary["thimbles"]["index"]["lost_events"],
               "object_dropped": m["object_dropped"],
               "min_squeeze_after_kill_n": min(x["squeeze_mean"] for x in after)}
    print("device kill/restart:", figures)
    record_property("device_restart", figures)
    assert m["object_dropped"] is False  # judged, and not dropped (None: not judged)
    assert figures["min_squeeze_after_kill_n"] > 5.0  # the grasp held
    assert lost_between and all(lost_between)  # feedback marked lost while it was down
    assert summary["thimbles"]["index"]["lost_events"] >= 1
    assert not summary["thimbles"]["index"]["feedback_lost_now"]  # back by the end
    assert figures["feedback_back_after_device_up_s"] <= 2.0, figures
    # the restarted device is commanded again (host → device flows too)
    assert any(s["mode"] == Mode.ACTIVE.name for _, s in new)  # recorded by name
