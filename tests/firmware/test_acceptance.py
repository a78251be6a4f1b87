"""pi_thimble.acceptance: every rejection reason, in order, the accepted paths, the series rule
(a lone outlier cannot lock the host out; a restarted host is accepted at once) and the ttl
against the measured delay."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pi_thimble.acceptance import (
    FUTURE_S,
    MIN_AGE_S,
    REORDER_S,
    SEQ_JUMP,
    Accepted,
    AcceptState,
    check,
    expired_at,
    seq_newer,
)
from pi_thimble.protocol import Command, CommandMode, Reject

DEV = 7


def cmd(seq: int = 1, t: float = 100.0, **kw) -> Command:
    base = dict(device_id=DEV, seq=seq, t_host=t, alpha=0.1, beta=-0.1, d=0.002, ttl=0.2)
    base.update(kw)
    return Command(**base)


def accept(c: Command, t_rx: float, st: AcceptState | None = None) -> AcceptState:
    r = check(c, t_rx, DEV, st if st is not None else AcceptState())
    assert isinstance(r, Accepted), r
    return r.state


def test_first_valid_command_is_accepted() -> None:
    r = check(cmd(), 5.0, DEV, AcceptState())
    assert isinstance(r, Accepted)
    assert r.state.seq == 1 and r.state.t_rx == 5.0 and r.age == MIN_AGE_S and r.new_series
    assert r.state.offset == pytest.approx(5.0 - 100.0)


def test_wrong_device() -> None:
    assert check(cmd(device_id=DEV + 1), 0.0, DEV, AcceptState()) is Reject.WRONG_DEVICE


@pytest.mark.parametrize("field", ["t_host", "alpha", "beta", "d", "ttl", "force_target"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_not_finite(field: str, bad: float) -> None:
    assert check(cmd(**{field: bad}), 0.0, DEV, AcceptState()) is Reject.NOT_FINITE


@pytest.mark.parametrize(
    "kw",
    [dict(alpha=3.2), dict(alpha=-3.2), dict(beta=4.0), dict(d=-0.001), dict(d=0.06),
     dict(ttl=0.0), dict(ttl=-1.0), dict(ttl=11.0), dict(force_target=-1.0),
     dict(force_target=60.0), dict(seq=-1), dict(seq=1 << 32), dict(mode=5)],
)
def test_out_of_range(kw: dict) -> None:
    assert check(cmd(**kw), 0.0, DEV, AcceptState()) is Reject.OUT_OF_RANGE


def test_wrong_device_is_checked_before_finiteness() -> None:
    assert check(cmd(device_id=0, alpha=math.nan), 0.0, DEV, AcceptState()) is Reject.WRONG_DEVICE


def test_force_mode_accepted() -> None:
    assert isinstance(check(cmd(mode=CommandMode.FORCE, force_target=2.0), 0.0, DEV,
                            AcceptState()), Accepted)


def test_duplicate_and_stale_seq() -> None:
    s = accept(cmd(seq=10, t=100.0), 1.0)
    assert check(cmd(seq=10, t=100.0), 1.01, DEV, s) is Reject.DUPLICATE
    assert check(cmd(seq=10, t=99.99), 1.01, DEV, s) is Reject.DUPLICATE
    assert check(cmd(seq=9, t=99.99), 1.01, DEV, s) is Reject.STALE
    assert check(cmd(seq=9, t=100.0), 1.01, DEV, s) is Reject.STALE
    assert isinstance(check(cmd(seq=11, t=100.01), 1.01, DEV, s), Accepted)
    # the same or an older seq with a later t_host is not from this series: another run
    for seq in (10, 9):
        r = check(cmd(seq=seq, t=100.01), 1.01, DEV, s)
        assert isinstance(r, Accepted) and r.new_series


def test_stale_host_time_older_than_the_last() -> None:
    s = accept(cmd(seq=10, t=100.0), 1.0)
    # newer seq, but its t_host before the last accepted one: a sender's seq and clock grow
    # together, so this is no command of this series (and not later: no new series either)
    assert check(cmd(seq=11, t=99.7), 1.01, DEV, s) is Reject.STALE
    assert check(cmd(seq=11, t=99.99), 1.01, DEV, s) is Reject.STALE
    # within REORDER_S (1 ms): two threads of one sender may take seq and time either way
    assert isinstance(check(cmd(seq=11, t=100.0 - REORDER_S / 2), 1.01, DEV, s), Accepted)


def test_expired_by_arrival_delay() -> None:
    s = accept(cmd(seq=1, t=100.0), 1.0)  # offset = -99
    s = accept(cmd(seq=2, t=100.01), 1.011, s)  # 1 ms later than the best: age 0.001
    # sent at 100.02, arrives 0.3 s late (offset says it should arrive at 1.02)
    assert check(cmd(seq=3, t=100.02), 1.32, DEV, s) is Reject.EXPIRED
    assert isinstance(check(cmd(seq=3, t=100.02, ttl=0.5), 1.32, DEV, s), Accepted)


def test_offset_snaps_down_and_creeps_up_slowly() -> None:
    s = accept(cmd(seq=1, t=100.0), 1.05)  # first arrival was 50 ms slow
    r = check(cmd(seq=2, t=100.1), 1.1, DEV, s)  # faster arrival: offset snaps down
    assert isinstance(r, Accepted) and r.age == MIN_AGE_S
    assert r.state.offset == pytest.approx(1.1 - 100.1)
    # slow drift (device clock 100 ppm faster) over 100 s of steady traffic is tolerated
    st_, t_host, t_rx = r.state, 100.1, 1.1
    for k in range(3, 1003):
        t_host += 0.1
        t_rx += 0.1 * (1 + 1e-4)
        out = check(cmd(seq=k, t=t_host), t_rx, DEV, st_)
        assert isinstance(out, Accepted)
        st_ = out.state


def test_resync_after_silence_accepts_a_restarted_host() -> None:
    s = accept(cmd(seq=500, t=100.0), 1.0)
    assert check(cmd(seq=1, t=5.0), 1.5, DEV, s) is Reject.STALE
    r = check(cmd(seq=1, t=5.0), 2.5, DEV, s)  # > resync_s (1 s) of silence
    assert isinstance(r, Accepted) and r.state.seq == 1 and r.age == MIN_AGE_S


def test_rejections_do_not_change_state() -> None:
    s = accept(cmd(seq=5), 1.0)
    for bad in (cmd(seq=5), cmd(seq=4), cmd(seq=6, alpha=math.nan), cmd(seq=6, device_id=1)):
        assert not isinstance(check(bad, 1.01, DEV, s), Accepted)
    assert isinstance(check(cmd(seq=6, t=100.01), 1.01, DEV, s), Accepted)


def test_seq_wraps() -> None:
    assert seq_newer(0, 0xFFFF_FFFF) and seq_newer(5, 0xFFFF_FFF0)
    assert not seq_newer(0xFFFF_FFFF, 0) and not seq_newer(3, 3)
    s = accept(cmd(seq=0xFFFF_FFFF), 1.0)
    assert isinstance(check(cmd(seq=0, t=100.01), 1.01, DEV, s), Accepted)


def test_expired_at() -> None:
    c = cmd(ttl=0.1)
    assert not expired_at(c, 1.0, 1.099) and expired_at(c, 1.0, 1.1001)


@given(seq=st.integers(0, 2**32 - 1), last=st.integers(0, 2**32 - 1))
def test_seq_order_is_antisymmetric(seq: int, last: int) -> None:
    if seq == last:
        assert not seq_newer(seq, last)
    elif (seq - last) % (1 << 32) != 1 << 31:
        assert seq_newer(seq, last) != seq_newer(last, seq)


@given(
    a=st.floats(allow_nan=True, allow_infinity=True),
    d=st.floats(allow_nan=True, allow_infinity=True),
    ttl=st.floats(allow_nan=True, allow_infinity=True),
)
def test_any_float_is_either_rejected_or_in_envelope(a: float, d: float, ttl: float) -> None:
    r = check(cmd(alpha=a, d=d, ttl=ttl), 0.0, DEV, AcceptState())
    if isinstance(r, Accepted):
        assert abs(a) <= math.pi and 0.0 <= d <= 0.05 and 0.0 < ttl <= 10.0
    else:
        assert r in (Reject.NOT_FINITE, Reject.OUT_OF_RANGE) or (
            r is Reject.EXPIRED and 0.0 < ttl <= MIN_AGE_S)


# ----------------------------------------------------------------------------- series rule


def _steady(n: int, seq0: int = 1000, t0: float = 100.0, rx0: float = 1.0,
            st: AcceptState | None = None) -> tuple[AcceptState, int, float, float]:
    """n commands at 100 Hz with a constant 2 ms delay; returns (state, seq, t_host, t_rx)."""
    s = st if st is not None else AcceptState()
    seq, t, rx = seq0, t0, rx0
    for _ in range(n):
        s = accept(cmd(seq=seq, t=t), rx, s)
        seq, t, rx = seq + 1, t + 0.01, rx + 0.01
    return s, seq, t, rx


@pytest.mark.parametrize("outlier", [
    dict(dseq=100_000, dt=0.0),          # seq far ahead
    dict(dseq=1, dt=1000.0),             # t_host far in the future
    dict(dseq=100_000, dt=1000.0),       # both
    dict(dseq=(1 << 31) - 2, dt=0.0),    # the farthest "newer" seq
    dict(dseq=-30, dt=0.002),            # a seq behind, a t_host just later
    dict(dseq=1 << 31, dt=0.002),        # the seq half the circle away
])
def test_a_lone_outlier_does_not_lock_out_the_steady_stream(outlier: dict) -> None:
    s, seq, t, rx = _steady(50)
    bad = cmd(seq=(seq + outlier["dseq"]) % (1 << 32), t=t + outlier["dt"])
    r = check(bad, rx, DEV, s)
    assert isinstance(r, Accepted) and r.new_series  # applied once: it may be a restart
    s = r.state
    # the host's very next command is accepted, and every one after it
    for k in range(200):
        out = check(cmd(seq=seq + k, t=t + 0.01 * k), rx + 0.001 + 0.01 * k, DEV, s)
        assert isinstance(out, Accepted), (k, out)
        assert not out.new_series  # back in the host's own series (its offset kept)
        s = out.state


def test_one_outlier_per_second_never_costs_the_host_a_command() -> None:
    s, seq, t, rx = _steady(10)
    rejected = applied_bad = 0
    for k in range(1000):  # 10 s at 100 Hz
        if k % 100 == 50:
            r = check(cmd(seq=seq + 10 ** 6 * (k + 1), t=t + 500.0), rx - 0.0005, DEV, s)
            if isinstance(r, Accepted):
                applied_bad += 1
                s = r.state
        out = check(cmd(seq=seq, t=t), rx, DEV, s)
        if isinstance(out, Accepted):
            s = out.state
        else:
            rejected += 1
        seq, t, rx = seq + 1, t + 0.01, rx + 0.01
    assert rejected == 0 and applied_bad == 10


@pytest.mark.parametrize("k", [1, 2, 10, SEQ_JUMP])
def test_a_forged_continuation_locks_the_host_out_for_at_most_one_period(k: int) -> None:
    """A forged command that continues the host's series (seq + k, the latest t_host the
    device can take as this host's) pushes the series ahead: the host's commands are
    accepted again once their t_host passes the forged one, within FUTURE_S + one period."""
    s, seq, t, rx = _steady(50)  # delay 2 ms: t_rx − offset = t_host + ... of the host
    est = rx - s.current.offset  # the host's clock as the device can estimate it
    forged = cmd(seq=seq - 1 + k, t=est + FUTURE_S * 0.9)
    r = check(forged, rx, DEV, s)
    assert isinstance(r, Accepted) and not r.new_series  # it continues the host's series
    s = r.state
    lost = 0
    for j in range(100):
        out = check(cmd(seq=seq + j, t=t + 0.01 * j), rx + 0.002 + 0.01 * j, DEV, s)
        if isinstance(out, Accepted):
            s = out.state
        else:
            lost += 1
            assert j == 0, (j, out)  # only the one command sent before the forged t_host
    assert lost <= 1


def test_a_restarted_host_is_accepted_at_once() -> None:
    s, seq, t, rx = _steady(50, seq0=5000)
    # same clock (a restarted process): seq starts again at 1, t_host later than all before
    r = check(cmd(seq=1, t=t + 0.2), rx + 0.2, DEV, s)
    assert isinstance(r, Accepted) and r.new_series
    s, *_ = _steady(100, seq0=2, t0=t + 0.21, rx0=rx + 0.21, st=r.state)
    # the old series' commands, replayed, are stale
    assert check(cmd(seq=seq - 5, t=t - 0.05), rx + 1.3, DEV, s) in (Reject.STALE,)
    # a restart whose seq is ahead (wall-clock seeded) is accepted at once too
    s, seq, t, rx = _steady(50, seq0=5000)
    r = check(cmd(seq=seq + 3_600_000, t=t + 5.0), rx + 5.0 - 0.5, DEV, s)
    assert isinstance(r, Accepted)


def test_replays_stay_stale_or_duplicate() -> None:
    s, seq, t, rx = _steady(50)
    for k in range(1, 50):  # every earlier command of the series
        assert check(cmd(seq=seq - k, t=t - 0.01 * k), rx, DEV, s) is (
            Reject.DUPLICATE if k == 1 else Reject.STALE)
    # a fresh (far-ahead) seq with an old host time is stale, not a new series
    assert check(cmd(seq=seq + 100_000, t=t - 30.0), rx, DEV, s) is Reject.STALE
    # a seq within the jump limit continues the series (lost commands)
    assert isinstance(check(cmd(seq=seq + SEQ_JUMP - 1, t=t), rx, DEV, s), Accepted)


def test_an_outlier_series_replayed_after_the_switch_back_gains_nothing() -> None:
    s, seq, t, rx = _steady(20)
    bad = cmd(seq=seq + 100_000, t=t + 1000.0)
    s = check(bad, rx, DEV, s).state  # type: ignore[union-attr]
    s = accept(cmd(seq=seq, t=t), rx + 0.001, s)  # the host: back to its series
    assert check(bad, rx + 0.002, DEV, s) is Reject.DUPLICATE  # the same frame again
    assert isinstance(check(cmd(seq=seq + 1, t=t + 0.01), rx + 0.01, DEV, s), Accepted)


# ----------------------------------------------------------------------------- ttl vs delay


def test_a_ttl_below_the_least_assumed_age_is_always_expired() -> None:
    # even at a new minimum delay (the measured part 0) or as the first command of a series
    assert check(cmd(ttl=1e-6), 5.0, DEV, AcceptState()) is Reject.EXPIRED
    s, seq, t, rx = _steady(20)
    for k in range(50):
        faster = rx - 0.0019 + 0.01 * k  # every one the fastest arrival yet
        assert check(cmd(seq=seq + k, t=t + 0.01 * k, ttl=1e-6), faster, DEV, s) is \
            Reject.EXPIRED
    assert check(cmd(seq=seq, t=t, ttl=MIN_AGE_S * 0.99), rx, DEV, s) is Reject.EXPIRED
    assert isinstance(check(cmd(seq=seq, t=t, ttl=MIN_AGE_S * 1.01), rx, DEV, s), Accepted)


def test_a_command_that_demonstrably_expired_is_rejected() -> None:
    s, seq, t, rx = _steady(20)  # offset learnt: 2 ms delay
    # 30 ms later than the least delay seen, ttl 20 ms: expired on arrival
    assert check(cmd(seq=seq, t=t, ttl=0.02), rx + 0.03, DEV, s) is Reject.EXPIRED
    # 10 ms later: age 10 ms + 1 ms < 20 ms, accepted
    r = check(cmd(seq=seq, t=t, ttl=0.02), rx + 0.01, DEV, s)
    assert isinstance(r, Accepted) and r.age == pytest.approx(0.011, abs=1e-4)


@given(ops=st.lists(st.tuples(st.booleans(), st.integers(-5, 5), st.floats(-2.0, 2.0),
                              st.sampled_from([1e-6, 0.005, 0.05, 0.5])),
                    min_size=1, max_size=60))
def test_two_senders_never_accept_a_replay_or_an_expired_command(ops: list) -> None:
    """Random interleavings of the host's steady stream and an attacker's random frames."""
    s, seq, t, rx = _steady(5)
    seen: set[tuple[int, float]] = set()
    for attacker, dseq, dt, ttl in ops:
        rx += 0.005
        if attacker:
            c = cmd(seq=(seq + dseq * 50_000) % (1 << 32), t=t + dt * 100.0, ttl=ttl)
        else:
            seq, t = seq + 1, t + 0.005
            c = cmd(seq=seq, t=t, ttl=0.5)
        r = check(c, rx, DEV, s)
        if isinstance(r, Accepted):
            assert (c.seq, c.t_host) not in seen  # never the same frame twice
            assert c.ttl > MIN_AGE_S
            seen.add((c.seq, c.t_host))
            s = r.state
        elif not attacker:
            pytest.fail(f"the host's command was rejected: {r}")


def test_a_lossy_reordering_duplicating_link_costs_only_the_late_copies() -> None:
    """The fault link's fates (20 ± 5 ms, 5 % lost, 5 % delayed by 10–60 ms more, 2 %
    duplicated): every copy is accepted at most once, no command expires (ttl 0.1 s), and
    only commands that arrived after a newer one (late) or twice are rejected."""
    import random

    rng = random.Random(7)
    events = []
    t = 1000.0
    for k in range(5000):
        t += 0.01 + rng.uniform(0.0, 0.002)
        if rng.random() < 0.05:
            continue
        d = rng.uniform(0.015, 0.025) + (rng.uniform(0.01, 0.06) if rng.random() < 0.05 else 0)
        c = cmd(seq=k, t=t, ttl=0.1)
        events.append((t + 5000.0 + d, c))
        if rng.random() < 0.02:
            events.append((t + 5000.0 + d + rng.uniform(0.0, 0.05), c))
    events.sort(key=lambda e: e[0])
    s = AcceptState()
    seen: set[int] = set()
    newest = -1
    for t_rx, c in events:
        r = check(c, t_rx, DEV, s)
        if isinstance(r, Accepted):
            assert c.seq not in seen and c.seq > newest
            seen.add(c.seq)
            newest = c.seq
            s = r.state
        else:
            assert r in (Reject.STALE, Reject.DUPLICATE), r
            assert c.seq in seen or c.seq < newest  # a second copy, or late
    assert len(seen) > 0.85 * 5000


# ----------------------------------------------------------------------------- version 2


def test_another_epoch_is_wrong_epoch_whatever_its_seq_t_host_and_ttl() -> None:
    s, seq, t, rx = _steady(20)
    for c in (cmd(seq=seq, t=t, epoch=9), cmd(seq=seq + 5, t=t + 1000.0, ttl=10.0, epoch=9),
              cmd(seq=seq, t=t, ttl=1e-6, epoch=9), cmd(seq=seq - 3, t=t - 60.0, epoch=0)):
        assert check(c, rx, DEV, s, epoch=0x1234) is Reject.WRONG_EPOCH, c
    # checked after the device id, before the series and the ttl
    assert check(cmd(device_id=DEV + 1, epoch=9), rx, DEV, s, epoch=0x1234) is \
        Reject.WRONG_DEVICE
    ok = check(cmd(seq=seq, t=t, epoch=0x1234), rx, DEV, s, epoch=0x1234)
    assert isinstance(ok, Accepted) and ok.in_control


def test_an_outlier_is_not_in_control_the_host_is() -> None:
    s, seq, t, rx = _steady(50)
    r = check(cmd(seq=seq + 100_000, t=t), rx, DEV, s)
    assert isinstance(r, Accepted) and r.new_series and not r.in_control
    back = check(cmd(seq=seq, t=t), rx + 0.001, DEV, r.state)
    assert isinstance(back, Accepted) and back.in_control and not back.new_series


@pytest.mark.parametrize("ahead_ms", [22.0, 25.0, 29.0, 29.9, 30.0, 30.5, 31.0, 35.0])
def test_series_at_the_ahead_bound_never_cost_the_host_a_command(ahead_ms: float) -> None:
    """Eight interleaved attacker series of two frames each, ``ahead_ms`` ahead of the host's
    clock (± 1 ms of jitter on each frame): every host command is accepted into the host's own
    series, and that series is never forgotten to make room."""
    import random

    rng = random.Random(int(ahead_ms * 10))
    s, seq, t, rx = _steady(50)
    lost = 0
    a_seq = [rng.randrange(1 << 32) for _ in range(8)]
    for k in range(200):
        out = check(cmd(seq=seq, t=t), rx, DEV, s)
        if isinstance(out, Accepted):
            assert not out.new_series and out.in_control, k
            s = out.state
        else:
            lost += 1
        if k < 160:  # the attack: a frame of series k % 8 after each host command
            i = k % 8
            a_seq[i] = (a_seq[i] + 1) % (1 << 32)
            jitter = rng.uniform(-0.001, 0.001)
            a = check(cmd(seq=a_seq[i], t=t + ahead_ms / 1000.0 + jitter), rx + 0.002, DEV, s)
            if isinstance(a, Accepted):
                s = a.state
        seq, t, rx = seq + 1, t + 0.01, rx + 0.01
    assert lost == 0


def test_a_burst_of_new_series_never_evicts_the_series_in_control() -> None:
    s, seq, t, rx = _steady(30)
    for j in range(20):  # 20 two-frame series in one burst, each later than the last
        for n in range(2):
            r = check(cmd(seq=10_000 * (j + 1) + n, t=t + 0.001 * j + 1e-4 * n), rx, DEV, s)
            if isinstance(r, Accepted):
                s = r.state
    assert any(k.seq == seq - 1 for k in (s.current, *s.others))  # the host's last
    out = check(cmd(seq=seq, t=t), rx, DEV, s)  # the host's next, behind the burst's
    assert isinstance(out, Accepted) and not out.new_series and out.in_control
