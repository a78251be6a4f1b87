"""ThimbleClient over real links: latest state, gaps, age, staleness, commands, info."""

from __future__ import annotations

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pi_thimble.errors import ConfigError, LinkError
from pi_thimble.links.serial_link import SerialLink
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import CommandMode, ProtocolError

from host.bridge.client import SEQ_MOD, SequenceTracker, ThimbleClient, seq_delta


# -- the sequence arithmetic -----------------------------------------------------------------
def test_tracker_counts_gaps_duplicates_and_late() -> None:
    t = SequenceTracker()
    for s in (10, 11, 13, 13, 16, 12):  # lost 12, 14, 15; 13 twice; 12 comes late
        t.update(s)
    assert (t.received, t.duplicates, t.late) == (6, 1, 1)
    assert t.lost == 2  # 14 and 15 (12 arrived after all)
    assert t.last_seq == 16


def test_tracker_wraps_and_detects_restart() -> None:
    t = SequenceTracker()
    for s in (SEQ_MOD - 2, SEQ_MOD - 1, 0, 2):
        t.update(s)
    assert (t.lost, t.restarts) == (1, 0)
    t.update(5_000_000)  # forward jump: a long gap
    t.update(0)  # far backwards: the sender restarted
    assert t.restarts == 1 and t.last_seq == 0


@settings(deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=300),
       st.integers(0, SEQ_MOD - 1))
def test_polled_loss_matches_what_was_dropped(plan: list[tuple[bool, bool]], start: int) -> None:
    """Polling the newest (seq, count) now and then counts exactly the states dropped between
    the first and the last poll. ``plan[i] = (delivered, polled after it)``."""
    t = SequenceTracker()
    count = 0
    polls: list[tuple[int, int]] = []  # (index, count) at each poll
    for i, (ok, poll) in enumerate(plan):
        if ok:
            count += 1
            if poll:
                t.update_polled((start + i) % SEQ_MOD, count)
                polls.append((i, count))
    if not polls:
        assert t.received == 0 and t.lost == 0
        return
    (i0, c0), (i1, c1) = polls[0], polls[-1]
    assert t.lost == (i1 - i0) - (c1 - c0)
    assert t.received == c1


def test_client_refuses_bad_settings(null_modem) -> None:
    link = SerialLink(null_modem.path_b, "host", 1)
    try:
        with pytest.raises(ConfigError, match="ttl"):
            ThimbleClient(link, ttl=0.0)
        with pytest.raises(ConfigError, match="stale_after"):
            ThimbleClient(link, stale_after=-1.0)
    finally:
        link.close()


def test_seq_delta_is_signed_on_the_circle() -> None:
    assert seq_delta(0, SEQ_MOD - 1) == 1
    assert seq_delta(SEQ_MOD - 1, 0) == -1
    assert seq_delta(5, 5) == 0


# -- over a serial null modem ------------------------------------------------------------------
def test_client_over_serial(null_modem, fake_thimble, wait_until) -> None:
    dev = fake_thimble(
        lambda on_msg, info: SerialLink(null_modem.path_a, "device", 7, on_message=on_msg,
                                       info_provider=info),
        device_id=7, rate_hz=200.0, skip=10,
    )
    with ThimbleClient(SerialLink(null_modem.path_b, "host", 7), ttl=0.2,
                       stale_after=0.2) as client:
        assert wait_until(lambda: client.state() is not None, 5.0)
        assert wait_until(lambda: client.stats().received >= 60, 10.0)
        st_ = client.stats()
        # every 10th state is never sent: 10 % loss
        assert st_.lost > 0
        assert 0.05 < st_.loss_rate < 0.5, st_  # 10 %, plus whatever a busy machine drops
        assert not client.feedback_lost and not client.stale(0.2)
        age = client.age()
        assert age is not None and 0.0 <= age < 0.2

        sent = [client.command(0.1, -0.05, 0.002), client.command_pose((0.0, 0.02, 0.001)),
                client.command_force(0.0, 0.0, 2.5)]
        assert [c.seq for c in sent] == [sent[0].seq + i for i in range(3)]
        assert sent[2].mode == CommandMode.FORCE and sent[2].force_target == 2.5
        assert all(c.ttl == 0.2 and c.device_id == 7 for c in sent)
        assert sent[0].t_host <= sent[1].t_host <= time.monotonic()
        # the serial link drops a frame rather than block when the port is full: on a
        # loaded machine one may go missing, so resend until the device has seen them all
        for _ in range(20):
            if wait_until(lambda s=sent: {c.seq for c in s} <= {c.seq for c in dev.commands}, 0.5):
                break
            sent = [client.command(0.1, -0.05, 0.002), client.command_pose((0.0, 0.02, 0.001)),
                    client.command_force(0.0, 0.0, 2.5)]
        got = {c.seq: c for c in dev.commands}
        assert {c.seq for c in sent} <= set(got)
        assert got[sent[1].seq].beta == pytest.approx(0.02, abs=1e-6)
        assert got[sent[2].seq].mode == CommandMode.FORCE
        seqs = [c.seq for c in dev.commands]
        assert seqs == sorted(seqs)  # increasing sequence numbers, in order

        info = client.info(timeout=2.0)
        assert info is not None and info.name == "index" and info.device_id == 7

        with pytest.raises(ProtocolError):
            client.command(float("nan"), 0.0, 0.0)
        with pytest.raises(ProtocolError):
            client.command(0.0, 0.0, 0.5)  # d beyond the protocol's 0.05 m

        dev.paused = True
        assert wait_until(lambda: client.feedback_lost, 5.0)
        assert client.stale(0.2)
        dev.paused = False
        assert wait_until(lambda: not client.feedback_lost, 5.0)


def test_client_state_is_latest_only(null_modem, fake_thimble, wait_until) -> None:
    """A client that is not polled for a while gets the newest state, not a backlog."""
    dev = fake_thimble(
        lambda on_msg, info: SerialLink(null_modem.path_a, "device", 3, on_message=on_msg,
                                       info_provider=info),
        device_id=3, rate_hz=200.0,
    )
    with ThimbleClient(SerialLink(null_modem.path_b, "host", 3)) as client:
        assert wait_until(lambda: client.state() is not None, 5.0)
        first = client.state()
        # 100 more states sent (0.5 s at 200 Hz; longer when this test gets little CPU, as
        # beside `make test`'s real-time group), the client not polled meanwhile
        sent0 = dev.sent
        assert wait_until(lambda: dev.sent - sent0 >= 100, 10.0), dev.sent - sent0
        time.sleep(0.05)  # the last ones on their way
        newest = client.state()
        assert first is not None and newest is not None
        # a queue would hand out the state after `first`; the latest slot skips ahead
        assert newest.seq - first.seq >= 50, (first.seq, newest.seq)


# -- over Zenoh ----------------------------------------------------------------------------------
def test_client_over_zenoh(zenoh_pair, fake_thimble, wait_until, prefix) -> None:
    dev_session, host_session = zenoh_pair
    dev = fake_thimble(
        lambda on_msg, info: ZenohLink(dev_session, prefix, "device", 4, on_message=on_msg,
                                       info_provider=info),
        device_id=4, rate_hz=100.0,
    )
    with ThimbleClient.open("zenoh", 4, session=host_session, prefix=prefix) as client:
        assert wait_until(lambda: client.state() is not None, 5.0)
        cmd = client.command(0.05, 0.0, 0.001)
        assert wait_until(lambda: any(c.seq == cmd.seq for c in dev.commands), 5.0)
        info = client.info(timeout=2.0)
        assert info is not None and info.device_id == 4
    assert client.link.closed  # the client opened the link, so it closed it
    with pytest.raises(LinkError):
        client.command(0.0, 0.0, 0.0)



def test_commands_echo_the_device_epoch(null_modem, fake_thimble, wait_until) -> None:
    """Every command carries the epoch of the newest State (the stand-in's), by itself."""
    dev = fake_thimble(
        lambda on_msg, info: SerialLink(null_modem.path_a, "device", 7, on_message=on_msg,
                                       info_provider=info), device_id=7)
    with ThimbleClient(SerialLink(null_modem.path_b, "host", 7)) as client:
        # (the stand-in publishes from the start: its first State may already be in)
        assert wait_until(lambda: client.state() is not None, 5.0)
        want = client.state().epoch
        assert want != 0 and client.epoch == want
        assert client.command(0.0, 0.0, 0.001).epoch == want
        assert wait_until(lambda: any(c.epoch == want for c in dev.commands), 5.0)


def test_a_thimble_of_protocol_1_is_refused_by_name(null_modem, wait_until) -> None:
    """A thimble that still speaks version 1 (its frames packed by hand): its States are
    BAD_VERSION at the host's link, never BAD_LENGTH, and the client refuses to command it
    with one line naming both versions and the fix."""
    import os
    import struct

    from pi_thimble.framing import frame
    from pi_thimble.protocol import Reject

    from host.bridge.client import VersionMismatchError

    v1_state = struct.pack("<2sBBH", b"PT", 1, 2, 112) + struct.pack("<H", 7) + bytes(110)
    fd = os.open(null_modem.path_a, os.O_RDWR | os.O_NOCTTY)
    try:
        with ThimbleClient(SerialLink(null_modem.path_b, "host", 7)) as client:
            def heard() -> bool:
                os.write(fd, frame(v1_state))
                return client.version_problem() is not None

            assert wait_until(heard, 5.0)
            counts = client.link.stats.rejected
            assert counts[Reject.BAD_VERSION] >= 1 and counts[Reject.BAD_LENGTH] == 0
            with pytest.raises(VersionMismatchError) as ei:
                client.command(0.0, 0.0, 0.001)
            text = str(ei.value)
            assert "protocol version 1" in text and "this host speaks 2" in text
            assert "thimble-host deploy" in text and "\n" not in text
            with pytest.raises(VersionMismatchError):
                client.check_version(0.2)
            assert client.stats().commands_sent == 0
    finally:
        os.close(fd)
