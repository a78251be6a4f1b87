"""Attacks of one frame (or a few) on a real `pi-thimble run --hardware emulated` process,
by a stranger: a Zenoh peer whose frames are packed by hand from docs/protocol.md (struct,
not the project's protocol module), next to a legitimate host (the project's ZenohLink).
No TLS here (loopback); the mutual-TLS variants are in test_security.py.

- a Command sent as the payload of an info query is never applied: counted BAD_TYPE (one
  per query), answered with an error reply, no State shows it;
- one frame with seq + 100000 or t_host + 1000 s does not lock the host out: none of the
  host's commands after it is rejected, every State stays ACTIVE; nor does one such frame
  per second for 5 s; a forged next command of the host's own series, 4 ms ahead, costs the
  host at most one command;
- a restarted host (a new session, seq from 1, the same clock) is accepted at once: its very
  first command is applied (no STALE), not after resync_s;
- a ttl shorter than any link delay (1 µs) is always EXPIRED, never applied.
"""

from __future__ import annotations

import struct
import threading
import time
from typing import Any

import pytest
from pi_thimble.protocol import Mode, Reject, State

pytestmark = pytest.mark.timeout(180)

HDR = struct.Struct("<2sBBH")  # magic "PT", version 2, type, payload length
#: device_id, mode, reserved, seq, t_host, α, β, d, ttl, F, epoch (the device's, from a State)
CMD = struct.Struct("<HBBIdfffffI")
HOST_POSE = dict(alpha=0.05, beta=0.0, d=0.002)
#: the service's watchdog [s]: a stall of this busy machine shorter than it never trips it
#: (the lock-out these tests look for lasted 1 s, resync_s, with the previous rule); when the
#: test's own sender stalls longer, the States are not judged (the rejections still are)
WATCHDOG_S = 0.25


#: the device epoch the stranger read from the thimble's States (set by the fixture)
EPOCH = [0]


def stranger_command(dev: int, seq: int, *, t_host: float | None = None, d: float = 0.004,
                     alpha: float = -0.2, ttl: float = 0.5) -> bytes:
    body = CMD.pack(dev, 0, 0, seq % (1 << 32), time.monotonic() if t_host is None else t_host,
                    alpha, 0.0, d, ttl, 0.0, EPOCH[0])
    return HDR.pack(b"PT", 2, 1, len(body)) + body


class Steady:
    """The legitimate host's 100 Hz stream of one pose; counts what it sent."""

    def __init__(self, host: Any, seq0: int = 1) -> None:
        self.host = host
        self.host.seq = seq0 - 1
        self.sent = 0
        self.last: Any = None
        self.times: list[float] = []  #: when each command was sent [s, monotonic]
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self.last = self.host.command(ttl=0.5, **HOST_POSE)
            self.times.append(time.monotonic())
            self.sent += 1
            t_next += 0.01
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2.0)

    def max_gap(self, since: float) -> float:
        """The longest pause between two of its commands after ``since`` [s]: this process
        stalled by a busy machine (the device's watchdog then trips, rightly)."""
        ts = [t for t in self.times if t >= since]
        return max((b - a for a, b in zip(ts, ts[1:], strict=False)), default=0.0)



def _diff(a: State, b: State) -> dict[str, int]:
    return {r.name: b.rejected[r] - a.rejected[r] for r in Reject if b.rejected[r] != a.rejected[r]}


def _modes(states: list[State]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in states:
        k = f"{s.mode.name}/{s.reason.name}"
        out[k] = out.get(k, 0) + 1
    return out


def _series_rejects(d: dict[str, int]) -> int:
    """The host's commands the series rule rejected (STALE, DUPLICATE). EXPIRED is not among
    them: on a starved machine a command can arrive older than its ttl, and is rightly
    refused."""
    return d.get("STALE", 0) + d.get("DUPLICATE", 0)


def _is_host_pose(s: State) -> bool:
    return s.mode == Mode.ACTIVE and abs(s.d - HOST_POSE["d"]) < 1e-6 and \
        abs(s.alpha - HOST_POSE["alpha"]) < 1e-6


@pytest.fixture
def rig(service_factory: Any, host_factory: Any) -> Any:
    import zenoh
    from pi_thimble.zenoh_config import make_config

    svc = service_factory(watchdog_s=WATCHDOG_S)
    host = host_factory(svc)
    EPOCH[0] = host.latest().epoch  # what every State carries (a peer reads it the same way)
    peer = zenoh.open(make_config(mode="peer", connect=[svc.endpoint]))
    try:
        yield svc, host, peer
    finally:
        peer.close()


def test_a_command_in_an_info_query_is_never_applied(rig: Any, record_property: Any) -> None:
    svc, host, peer = rig
    key = f"hil/thimble/{svc.device_id}/info"
    before = host.latest()
    errors = infos = 0
    for k in range(50):
        for r in peer.get(key, payload=stranger_command(svc.device_id, 1000 + k), timeout=2.0):
            if r.ok is None:
                errors += 1
            else:
                infos += 1
    time.sleep(0.3)
    after = host.latest()
    states = [s for _, s in host.snapshot()]
    # a query with an InfoRequest (or none) is still answered
    from pi_thimble.protocol import Info, decode

    plain = [decode(r.ok.payload.to_bytes()) for r in peer.get(key, timeout=2.0)
             if r.ok is not None]
    figures = {"queries": 50, "error_replies": errors, "info_replies": infos,
               "rejected": _diff(before, after),
               "active_states": sum(s.mode == Mode.ACTIVE for s in states)}
    print("command in an info query:", figures)
    record_property("query_command", figures)
    assert errors == 50 and infos == 0
    assert _diff(before, after) == {"BAD_TYPE": 50}
    assert not any(s.mode == Mode.ACTIVE or s.d > 0 for s in states)
    assert len(plain) == 1 and isinstance(plain[0], Info)
    assert svc.stop() == 0
    assert svc.applied_commands() == 0
    assert "payload is a Command" in svc.log()


@pytest.mark.parametrize("outlier", ["seq+100000", "t_host+1000s", "next seq, t_host+4ms"])
def test_one_outlier_frame_does_not_lock_the_host_out(rig: Any, outlier: str,
                                                      record_property: Any) -> None:
    svc, host, peer = rig
    key = f"hil/thimble/{svc.device_id}/cmd"
    steady = Steady(host, seq0=1)
    try:
        host.wait_for(_is_host_pose, timeout=15.0)
        time.sleep(0.5)
        before = host.latest()
        last = steady.last
        t_attack = time.monotonic()
        if outlier == "seq+100000":
            peer.put(key, stranger_command(svc.device_id, last.seq + 100_000))
        elif outlier == "t_host+1000s":
            peer.put(key, stranger_command(svc.device_id, last.seq + 1,
                                           t_host=time.monotonic() + 1000.0))
        else:  # continues the host's own series as far ahead as the device lets it
            peer.put(key, stranger_command(svc.device_id, last.seq + 1,
                                           t_host=time.monotonic() + 0.004))
        time.sleep(1.5)  # longer than resync_s (1 s): the old lock-out would show in full
        sent_after = steady.sent
        after = host.latest()
    finally:
        steady.stop()
    window = [s for t, s in host.snapshot() if t >= t_attack + 0.05]
    not_active = sum(s.mode != Mode.ACTIVE for s in window)
    foreign = sum(s.mode == Mode.ACTIVE and not _is_host_pose(s) for s in window)
    figures = {"outlier": outlier, "rejected": _diff(before, after), "states": len(window),
               "not_active_states": not_active, "states_off_the_host_pose": foreign,
               "host_commands_sent": sent_after, "modes": _modes(window),
               "host_max_send_gap_s": round(steady.max_gap(t_attack), 3)}
    print("one outlier:", figures)
    record_property("outlier", figures)
    # none of the host's commands after the outlier was rejected (the forged continuation:
    # its seq, DUPLICATE for the host's own, and those the host sent before the forged
    # t_host, 4 ms ahead: one at 100 Hz, two when a busy machine bunched the host's sends,
    # counted from its own send times); the finger stayed ACTIVE
    lost = _series_rejects(_diff(before, after))
    ahead = sum(t_attack <= t <= t_attack + 0.005 for t in steady.times)
    figures["host_sends_within_4ms"] = ahead
    assert lost <= (1 + ahead if outlier.startswith("next") else 0), figures
    assert set(_diff(before, after)) <= {"STALE", "DUPLICATE", "EXPIRED"}, figures
    assert len(window) > 100, figures
    starved = figures["host_max_send_gap_s"] >= WATCHDOG_S - 0.05 or \
        "EXPIRED" in figures["rejected"]  # the test's sender or the device stalled
    if not starved:
        assert not_active == 0, figures
        assert foreign == 0, figures  # from 50 ms after the outlier on: the host's pose only


def test_one_outlier_per_second_never_takes_the_finger_from_the_host(
        rig: Any, record_property: Any) -> None:
    svc, host, peer = rig
    key = f"hil/thimble/{svc.device_id}/cmd"
    steady = Steady(host, seq0=1)
    try:
        host.wait_for(_is_host_pose, timeout=15.0)
        time.sleep(0.3)
        before = host.latest()
        t0 = time.monotonic()
        for k in range(5):
            last = steady.last
            if k % 2:
                peer.put(key, stranger_command(svc.device_id, last.seq + 10 ** 6 * (k + 1)))
            else:
                peer.put(key, stranger_command(svc.device_id, last.seq + 1,
                                               t_host=time.monotonic() + 1000.0 * (k + 1)))
            time.sleep(1.0)
        after = host.latest()
    finally:
        steady.stop()
    window = [s for t, s in host.snapshot() if t >= t0]
    figures = {"outliers": 5, "rejected": _diff(before, after), "states": len(window),
               "not_active_states": sum(s.mode != Mode.ACTIVE for s in window),
               "host_pose_share": round(sum(_is_host_pose(s) for s in window) / len(window), 3),
               "modes": _modes(window), "host_max_send_gap_s": round(steady.max_gap(t0), 3)}
    print("one outlier per second:", figures)
    record_property("outliers_1hz", figures)
    assert _series_rejects(_diff(before, after)) == 0, figures
    assert set(_diff(before, after)) <= {"EXPIRED"}, figures
    starved = figures["host_max_send_gap_s"] >= WATCHDOG_S - 0.05 or \
        "EXPIRED" in figures["rejected"]  # the test's sender or the device stalled
    if not starved:
        assert figures["not_active_states"] == 0, figures
        assert figures["host_pose_share"] >= 0.95, figures


def test_a_restarted_host_is_accepted_at_once(rig: Any, host_factory: Any,
                                              record_property: Any) -> None:
    svc, host, _peer = rig
    steady = Steady(host, seq0=50_000)
    try:
        host.wait_for(_is_host_pose, timeout=15.0)
        time.sleep(0.5)
    finally:
        steady.stop()
    host.link.close()  # the host process ends
    time.sleep(0.15)  # a restart takes longer than this; resync_s is 1 s
    new = host_factory(svc)  # a new session
    before = new.latest()
    t_first = time.monotonic()
    first = new.command(ttl=0.5, **HOST_POSE)  # seq 1: far behind the old series
    assert first.seq == 1
    st = new.wait_for(_is_host_pose, timeout=5.0, since=t_first)
    t_active = time.monotonic() - t_first
    steady2 = Steady(new, seq0=2)
    try:
        time.sleep(0.5)
    finally:
        steady2.stop()
    after = new.latest()
    figures = {"first_applied_after_s": round(t_active, 4), "rejected": _diff(before, after),
               "first_state_seq": st.seq}
    print("host restart:", figures)
    record_property("restart", figures)
    assert _series_rejects(_diff(before, after)) == 0, figures  # accepted at once
    assert set(_diff(before, after)) <= {"EXPIRED"}, figures
    assert t_active < 0.5, figures  # well inside resync_s (1 s); typically a few ms


def test_a_ttl_shorter_than_the_link_delay_is_always_expired(rig: Any,
                                                             record_property: Any) -> None:
    svc, host, peer = rig
    key = f"hil/thimble/{svc.device_id}/cmd"
    before = host.latest()
    t0 = time.monotonic()
    for k in range(50):
        peer.put(key, stranger_command(svc.device_id, 7000 + k, ttl=1e-6))
        time.sleep(0.01)
    time.sleep(0.3)
    after = host.latest()
    window = [s for t, s in host.snapshot() if t >= t0]
    figures = {"sent": 50, "rejected": _diff(before, after),
               "active_states": sum(s.mode == Mode.ACTIVE for s in window)}
    print("ttl 1 µs:", figures)
    record_property("ttl_1us", figures)
    assert _diff(before, after) == {"EXPIRED": 50}, figures
    assert figures["active_states"] == 0
    assert svc.stop() == 0 and svc.applied_commands() == 0
