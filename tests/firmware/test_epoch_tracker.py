"""The host's choice of the device epoch its Commands echo (pi_thimble.links.base.EpochTracker):
a late or reordered State of the old epoch never takes it back, a restart is followed."""

from __future__ import annotations

from pi_thimble.links.base import EpochTracker


def test_the_first_state_gives_the_epoch_and_an_idle_renewal_is_taken_at_once() -> None:
    e = EpochTracker()
    assert e.epoch == 0
    e.state(111, 10)
    assert e.epoch == 111
    e.state(222, 11)  # an idle spell renewed it; seq goes on
    assert e.epoch == 222


def test_a_late_state_of_the_old_epoch_does_not_take_it_back() -> None:
    e = EpochTracker()
    for k in range(10, 20):
        e.state(111, k)
    e.state(222, 20)
    for late in (18, 19, 19):  # reordered and duplicated on a lossy link
        e.state(111, late)
        assert e.epoch == 222
    e.state(222, 21)
    assert e.epoch == 222


def test_a_restarted_device_is_followed_after_a_second_state() -> None:
    e = EpochTracker()
    for k in range(500, 510):
        e.state(111, k)
    e.state(333, 0)  # a restart: a new epoch, seq from 0
    assert e.epoch == 111  # one State could be a stray
    e.state(333, 0)  # a duplicate of it does not confirm
    assert e.epoch == 111
    e.state(333, 1)
    assert e.epoch == 333
    e.state(111, 509)  # the old device's last State, late
    assert e.epoch == 333
