"""The device service on a simulated clock (emulated hardware): the epoch (new at start and
after an idle spell, carried by every State and Info, echoed by every accepted command) and
the hold of the command in force (an outlier or a short ttl expires only itself: the device
goes back to the still-valid command of the series in control, never SAFE/WATCHDOG)."""

from __future__ import annotations

import pytest
from pi_thimble import config
from pi_thimble.device import DeviceService
from pi_thimble.hardware import open_hardware
from pi_thimble.protocol import Command, Mode, Reject

HOST = dict(alpha=0.05, beta=0.0, d=0.002)
ATTACK = dict(alpha=-0.2, beta=0.0, d=0.004)


class Rig:
    """One device, its clock in our hands; ``run(s)`` steps the loop's periods."""

    def __init__(self) -> None:
        cfg = config.load()
        import dataclasses

        cfg = dataclasses.replace(cfg, hardware=dataclasses.replace(cfg.hardware,
                                                                    backend="emulated"))
        self.now = 0.0
        self.hw = open_hardware(cfg, clock=lambda: self.now)
        self.dev = DeviceService(cfg, self.hw, clock=lambda: self.now)
        self.seq = 1000
        self.states: list = []

    def host(self, ttl: float = 0.1, **kw) -> None:
        self.seq += 1
        self.send(Command(device_id=self.dev.device_id, seq=self.seq, t_host=self.now + 50.0,
                          ttl=ttl, epoch=kw.pop("epoch", self.dev.epoch), **HOST, **kw))

    def send(self, c: Command) -> None:
        self.dev.on_message(c)

    def tick(self) -> None:
        self.dev._tick(self.now)
        self.states.append(self.dev.state(self.now))

    def advance(self, dt: float) -> None:
        """Time passes by ``dt`` [s]: the safety events within it are handled as the loop
        would (it wakes at each watchdog deadline)."""
        end = self.now + dt
        while True:
            ev = self.dev.safety.next_event()
            if ev is None or ev > end or ev <= self.now:
                break
            self.now = ev + 1e-9
            self.dev._update_safety(self.now)
            self.states.append(self.dev.state(self.now))
        self.now = end

    def close(self) -> None:
        self.hw.close()


@pytest.fixture
def rig():
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def _steady(rig: Rig, periods: int) -> None:
    for _ in range(periods):
        rig.host()
        rig.advance(0.005)
        rig.tick()
        rig.advance(0.005)


@pytest.mark.parametrize("ttl_ms", [1.001, 1.5, 2.0, 3.0, 5.0, 8.0, 20.0, 49.0])
def test_a_short_ttl_outlier_never_sends_the_thimble_safe(rig: Rig, ttl_ms: float) -> None:
    _steady(rig, 20)
    assert rig.dev.safety.mode == Mode.ACTIVE
    trips = rig.dev.safety.watchdog_trips
    # one frame of another series (t_host later than the host's, seq far ahead), short ttl
    rig.send(Command(device_id=rig.dev.device_id, seq=rig.seq + 100_000,
                     t_host=rig.now + 50.001, ttl=ttl_ms / 1000.0, epoch=rig.dev.epoch,
                     **ATTACK))
    applied = rig.dev._target
    rig.advance(0.009)  # the host's next command comes one period after its last
    rig.tick()
    assert rig.dev.safety.watchdog_trips == trips
    assert all(s.mode == Mode.ACTIVE for s in rig.states)
    if ttl_ms < 9.0:  # the outlier's hold ended: the host's command is in force again
        assert rig.dev._target.d == pytest.approx(HOST["d"]) and rig.dev.fallbacks == 1
    else:
        assert applied.d == pytest.approx(ATTACK["d"])
    _steady(rig, 5)
    assert rig.dev._target.d == pytest.approx(HOST["d"])
    assert all(s.mode == Mode.ACTIVE for s in rig.states)


def test_a_forged_continuation_with_a_short_ttl_never_sends_the_thimble_safe(rig: Rig) -> None:
    _steady(rig, 20)
    trips = rig.dev.safety.watchdog_trips
    # the host's next seq, 4 ms ahead of its clock, ttl 2 ms: it continues the host's series
    rig.send(Command(device_id=rig.dev.device_id, seq=rig.seq + 1, t_host=rig.now + 50.004,
                     ttl=0.002, epoch=rig.dev.epoch, **ATTACK))
    rig.advance(0.009)
    rig.tick()
    assert rig.dev.safety.watchdog_trips == trips and rig.dev.fallbacks == 1
    assert rig.dev._target.d == pytest.approx(HOST["d"])
    assert all(s.mode == Mode.ACTIVE for s in rig.states)


def test_the_host_own_ttl_still_ends_its_command(rig: Rig) -> None:
    """The fallback is to a still-valid command only: a host that stops is still stopped by
    the watchdog (hold min(watchdog, ttl) of its last command)."""
    _steady(rig, 10)
    rig.advance(0.2)
    rig.tick()
    assert rig.dev.safety.mode == Mode.SAFE and rig.dev.fallbacks == 0


def test_the_epoch_is_new_at_start_and_after_an_idle_spell(rig: Rig) -> None:
    other = Rig()
    try:
        assert rig.dev.epoch != 0 and other.dev.epoch not in (0, rig.dev.epoch)
    finally:
        other.close()
    e0 = rig.dev.epoch
    assert rig.dev.info().epoch == e0 and rig.dev.state(0.0).epoch == e0
    _steady(rig, 10)
    assert rig.dev.epoch == e0  # commanding: no change
    recorded = Command(device_id=rig.dev.device_id, seq=rig.seq + 1, t_host=rig.now + 50.0,
                       ttl=10.0, epoch=e0, **ATTACK)
    for _ in range(110):  # 1.1 s without a command: an idle spell
        rig.advance(0.01)
        rig.tick()
    assert rig.dev.epoch not in (e0, 0) and rig.states[-1].epoch == rig.dev.epoch
    before = rig.dev.rejected_totals()[Reject.WRONG_EPOCH]
    rig.send(recorded)  # recorded before the spell: refused whatever its t_host and ttl
    rig.tick()
    assert rig.dev.rejected_totals()[Reject.WRONG_EPOCH] == before + 1
    assert rig.dev.stats().commands_applied == 10
    rig.host()  # the host echoes the new epoch: applied at once
    rig.tick()
    assert rig.dev.stats().commands_applied == 11 and rig.dev.safety.mode == Mode.ACTIVE
