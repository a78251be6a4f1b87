"""One service, several thimbles: the shared chips opened once, every thimble in one loop.

A config with ``[[thimbles]]`` (:mod:`pi_thimble.rig`) runs here. The process owns each bus and
chip once (:func:`open_rig_hardware`: one SPI device or I2C bus, one ADC driver, the PCA9685
initialised once); each thimble gets a :class:`pi_thimble.hardware.Hardware` *view* of them —
its own ADC input and its own three servo channels — and its own unchanged
:class:`pi_thimble.device.DeviceService`: id, keys, limits, calibration, watchdog, safety
machine, counters and State stream. :class:`MultiService` runs their periods in one loop
thread (each period reads every thimble's ADC channel in turn, then runs its safety and
publishes its State); commands are applied on the links' receive threads as in a
single-thimble service. One lock is shared by every thimble, so two thimbles never touch the
shared buses at the same time. One Zenoh session serves them all (:func:`rig_links`).

Isolation: a thimble's bad command, watchdog trip or FAULT (open divider, its retry) touches
only its own state and its own channels; the servo driver's start-up and recovery leave a
running chip and the other channels alone. A fault of the shared bus itself (the I2C bus or the
chip NAKs) is seen by every thimble on it, as on the real rig.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import math
import threading
import time
from array import array
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from pi_thimble import __version__, kinematics, security, zenoh_config
from pi_thimble.buses import ByteStream, GpioPwm, I2cBus
from pi_thimble.config import Config, ZenohLinkConfig
from pi_thimble.device import (
    MAX_JITTER_SAMPLES,
    DeviceService,
    set_switch_interval,
    set_timer_slack,
)
from pi_thimble.drivers.servo import PCA9685, LgpioServo, Maestro, ServoOutput
from pi_thimble.errors import BusError, DriverError, ThimbleError
from pi_thimble.hardware import Buses, Hardware, close_all, make_adc, open_pi_buses
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Mode, ModeReason
from pi_thimble.rig import Rig
from pi_thimble.rig_guard import IdGuard
from pi_thimble.safety import SAFE_POSE
from pi_thimble.sdnotify import Notifier
from pi_thimble.service_setup import (
    StoppingNotice,
    install_stop_signals,
    load_calibration,
    run_loop_thread,
    zenoh_section,
)
from pi_thimble.zenoh_session import open_session

if TYPE_CHECKING:
    from pi_thimble.emulator.device import EmulatedThimble
    from pi_thimble.emulator.rig import SharedChips
    from pi_thimble.fsr import FsrCalibration

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- hardware


class RigHardware:
    """The shared chips of a rig and one :class:`Hardware` view per thimble."""

    def __init__(self, views: list[Hardware], closers: list[Callable[[], None]],
                 backend: str, shared: SharedChips | None = None) -> None:
        self.views = views
        self.backend = backend
        self.shared = shared  #: the emulated shared chips ("emulated" only)
        self._closers = closers
        self._closed = False

    def close(self) -> None:
        """Release every thimble's servos, then close chips and buses once. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for v in self.views:
            v.close()  # a view releases its channels; it owns nothing else
        close_all(self._closers)

    def __enter__(self) -> RigHardware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _servo_views(cfgs: Sequence[Config], i2c: I2cBus | None, stream: ByteStream | None,
                 pwm: GpioPwm | None) -> list[ServoOutput]:
    """One servo driver per thimble on the shared chip: the first initialises it, the others
    only claim their channels (the chip keeps running)."""
    out: list[ServoOutput] = []
    every = [ch for c in cfgs for ch in c.hardware.servos.channels]
    for c in cfgs:
        s = c.hardware.servos
        if s.driver == "pca9685":
            assert i2c is not None, "a PCA9685 is opened over the I2C bus"
            # only the first warns about channels driven by someone else (a restart after a
            # crash finds this service's own channels still running: not "someone else")
            out.append(PCA9685(i2c, address=s.i2c_address, channels=s.channels,
                               freq_hz=s.freq_hz, warn_shared=not out,
                               sibling_channels=[ch for ch in every
                                                 if ch not in s.channels]))
        elif s.driver == "maestro":
            assert stream is not None, "a Maestro is opened over its serial port"
            out.append(Maestro(stream, channels=s.channels))
        else:
            assert pwm is not None, "lgpio servos are driven over the GPIO chip"
            out.append(LgpioServo(pwm, gpios=s.gpios, freq_hz=s.freq_hz))
    return out


def open_rig_hardware(rig: Rig, clock: Callable[[], float] = time.monotonic) -> RigHardware:
    """Open the shared buses and chips once, and a view per thimble (``hardware.backend``)."""
    cfgs = rig.thimbles
    first = rig.shared
    backend = first.hardware.backend
    closers: list[Callable[[], None]] = []
    shared: SharedChips | None = None
    emus: list[EmulatedThimble] = []
    try:
        if backend == "emulated":
            shared, buses = _open_emulated_chips(rig, clock, closers, emus)
        else:  # the real buses, as a single thimble's (pi_thimble.hardware.open_pi) opens them
            buses = open_pi_buses(first.hardware.adc, first.hardware.servos, closers)
        # one ADC driver: every thimble reads its input
        adc = make_adc(first.hardware.adc, buses.spi, buses.adc_i2c)
        closers.append(adc.close)
        servos = _servo_views(cfgs, buses.servo_i2c, buses.stream, buses.pwm)
    except BaseException:
        for e in emus:
            e.close()
        close_all(closers, quiet=True)  # already failing: keep the first error
        raise
    views = [Hardware(adc=adc, servos=sv, channel=c.hardware.adc.channel,
                      oversample=c.hardware.adc.oversample, backend=backend,
                      emulator=emus[i] if emus else None)
             for i, (c, sv) in enumerate(zip(cfgs, servos, strict=True))]
    return RigHardware(views, closers, backend, shared)


def _open_emulated_chips(rig: Rig, clock: Callable[[], float],
                         closers: list[Callable[[], None]],
                         emus: list[EmulatedThimble]) -> tuple[SharedChips, Buses]:
    """The rig's shared emulated chips and one emulated thimble (physics) per thimble on them
    (appended to ``emus``); returns (the shared chips, their buses)."""
    # deferred: the emulator is loaded only for the emulated backend; a Pi never imports it
    from pi_thimble.emulator.device import EmulatedThimble
    from pi_thimble.emulator.rig import SharedChips  # deferred: as the line above

    shared = SharedChips(rig.shared, clock=clock)
    closers.append(shared.close)
    for c in rig.thimbles:
        emus.append(EmulatedThimble(c, seed=c.hardware.emulator.seed,
                                    faults=c.hardware.emulator.faults, clock=clock,
                                    shared=shared))
        closers.append(emus[-1].close)  # its truth file (the chips are the rig's)
    return shared, Buses(spi=shared.spi, adc_i2c=shared.i2c, servo_i2c=shared.i2c,
                         stream=shared.stream, pwm=shared.pwm)


# ----------------------------------------------------------------------------- the loop


class MultiService:
    """Several :class:`DeviceService` s, one loop thread, one hardware lock."""

    def __init__(self, rig: Rig, hardware: RigHardware,
                 calibrations: Sequence[FsrCalibration | None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rig = rig
        self.clock = clock
        self.services = [DeviceService(c, hw, cal, clock) for c, hw, cal in
                         zip(rig.thimbles, hardware.views, calibrations, strict=True)]
        self.lock = threading.RLock()
        for s in self.services:
            s._lock = self.lock  # one lock: the shared buses are used by one thimble at a time
        self.period = self.services[0].period
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.overruns = 0  #: periods of the shared loop missed entirely
        self.jitter_s: array[float] = self.services[0].jitter_s  # the shared loop's lateness [s]
        #: called on the loop thread after every period with the period's time [s]
        self.on_period: Callable[[float], None] | None = None

    def request_stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for s in self.services:
            s.request_stop()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def by_id(self, device_id: int) -> DeviceService:
        for s in self.services:
            if s.device_id == device_id:
                return s
        raise KeyError(device_id)

    def run(self, duration: float | None = None, shutdown: bool = True) -> None:
        """Run every thimble's periods until request_stop() (or ``duration`` [s])."""
        self.services[0]._set_realtime()
        set_timer_slack()
        set_switch_interval()
        gc.collect()
        gc.freeze()
        clock = self.clock
        svcs = self.services
        t0 = clock()
        t_end = math.inf if duration is None else t0 + duration
        with self.lock:
            for s in svcs:
                s._drive(t0, force_write=True)
        t_next = t0
        period = self.period
        while not self._stop.is_set():
            now = clock()
            if now >= t_end:
                break
            if now < t_next:
                wake_at = t_next
                for s in svcs:
                    ev = s.next_event()
                    if ev is not None and now < ev < wake_at:
                        wake_at = ev
                self._wake.wait(max(0.0, wake_at - now))
                self._wake.clear()
                now = clock()
            with self.lock:
                if now >= t_next:
                    late = now - t_next
                    missed = int(late / period) if late >= period else 0
                    if missed:
                        self.overruns += missed
                        t_next += missed * period
                    for s in svcs:
                        if len(s.jitter_s) < MAX_JITTER_SAMPLES:
                            s.jitter_s.append(late)
                        s._overruns += missed
                        s._tick(now)
                    t_next += period
                else:  # a safety event (watchdog deadline, end of a ramp) of some thimble
                    for s in svcs:
                        s._update_safety(now)
            if self.on_period is not None:
                self.on_period(now)
        if shutdown or self._stop.is_set():
            self._shutdown()

    def _shutdown(self) -> None:
        """Every thimble to its safe pose at once (ramped, still publishing), then release."""
        safe = kinematics.Pose(*SAFE_POSE)
        now = self.clock()
        log.info("shutting down: ramping every thimble to its safe pose")
        with self.lock:
            for s in self.services:
                s.safety.shutdown(now)
        ramp = max(s.cfg.safety.safe_ramp_s for s in self.services)
        t_end = now + ramp + self.period
        while True:
            now = self.clock()
            with self.lock:
                for s in self.services:
                    s._drive(now)
                    s._publish(now)
                if all(s._applied == safe for s in self.services) or now >= t_end:
                    break
            time.sleep(min(self.period, max(0.0, t_end - now)))
        with self.lock:
            for s in self.services:
                try:
                    s._write(s._pulses, now, force=True)
                except (BusError, DriverError) as exc:
                    log.error("thimble %d: could not write the safe pose: %s", s.device_id, exc)
                s.hw.release()
                # each thimble's last State shows its release (pulses 0), as a single one's
                s._pulses = (0.0, 0.0, 0.0)
                s._publish(self.clock())
        log.info("servos released")


# ----------------------------------------------------------------------------- links


def _rig_acl(rig: Rig, lc: ZenohLinkConfig) -> dict[str, Any]:
    """The device ACL of the shared session: every thimble's command key may be put on by the
    commanders (one :func:`pi_thimble.security.device_acl` per id, merged)."""
    acl = security.device_acl(lc.prefix, rig.shared.device.id, lc.acl.command_from)
    for rule in acl["rules"]:
        if rule["id"] == "cmd-in":
            rule["key_exprs"] = [f"{lc.prefix}/thimble/{c.device.id}/cmd" for c in rig.thimbles]
    return acl


@contextmanager
def rig_links(rig: Rig, args: argparse.Namespace | None,
              services: Sequence[DeviceService]) -> Iterator[list[ZenohLink]]:
    """``with rig_links(rig, args, services) as links:`` — one Zenoh session per ``[[links]]``
    entry, shared by every thimble: a device-role :class:`ZenohLink` per thimble on it (its
    own keys, liveliness token and info queryable). Zenoh flags (``--mode/--connect/
    --listen``) override the first link. On the way out the links close, then the sessions
    (:func:`pi_thimble.zenoh_session.open_session`: closed, Zenoh's callback threads joined,
    settled; a failing close is logged)."""
    import zenoh

    def closing_failed(exc: Exception) -> None:
        log.warning("closing zenoh session: %s", exc)

    links: list[ZenohLink] = []
    first = rig.shared
    with contextlib.ExitStack() as sessions:
        try:
            for i, lc in enumerate(first.links):
                assert isinstance(lc, ZenohLinkConfig)  # rig.py refuses others with several
                section = {**zenoh_section(lc),
                           **zenoh_config.device_section(lc, first.device.id)}
                zc = zenoh_config.config_from(args if i == 0 else None, section)
                if lc.security == "mtls" and lc.acl.enabled:
                    zc.insert_json5("access_control", json.dumps(_rig_acl(rig, lc)))
                try:
                    session = sessions.enter_context(
                        open_session(zc, on_close_error=closing_failed))
                except zenoh.ZError as exc:
                    raise ThimbleError(f"zenoh session of links[{i}] could not open: {exc}") \
                        from exc
                for svc in services:
                    link = ZenohLink(session, prefix=lc.prefix, role="device",
                                     device_id=svc.device_id)
                    svc.attach(link)
                    links.append(link)
            yield links
        finally:
            for link in links:
                link.close()


# ----------------------------------------------------------------------------- run


def run_rig(rig: Rig, args: argparse.Namespace | None, *, duration: float | None = None,
            install_signals: bool = True, notifier: Notifier | None = None) -> MultiService:
    """`pi-thimble run` for a ``[[thimbles]]`` config: hardware once, links on one session,
    the loop on its own thread until a signal (or ``duration``). Returns the stopped service."""
    _stopping = StoppingNotice(notifier)

    cals = [load_calibration(c) for c in rig.thimbles]
    hw = open_rig_hardware(rig)
    guards: list[IdGuard] = []
    try:
        multi = MultiService(rig, hw, cals)
        with rig_links(rig, args, multi.services) as links:
            try:
                for svc in multi.services:  # each thimble: its links on every session
                    guards.extend(IdGuard.attach_all(
                        [lk for lk in links if lk.device_id == svc.device_id], svc))
                names = ", ".join(f"{s.device_id} ({s.cfg.device.name})"
                                  for s in multi.services)
                status = (f"{len(multi.services)} thimbles {names} at "
                          f"{rig.shared.rates.loop_hz:g} Hz, "
                          f"hardware {rig.shared.hardware.backend}")
                if notifier is not None and notifier.enabled:
                    _systemd_hooks(multi, notifier, status)
                if install_signals:
                    install_stop_signals(multi.request_stop, _stopping)
                log.info("pi-thimble %s: %s, links %s", __version__, status,
                         ", ".join(sorted({link.describe() for link in links})))
                run_loop_thread(lambda: multi.run(duration=duration))
                return multi
            finally:  # before the links and sessions close
                _stopping("shutdown")
                for g in guards:
                    g.close()
    finally:
        _stopping("shutdown")  # (once: a later call does nothing)
        hw.close()


def _systemd_hooks(multi: MultiService, notifier: Notifier, status: str) -> None:
    ready = False
    last: tuple[tuple[Mode, ModeReason], ...] | None = None

    def on_period(now: float) -> None:
        nonlocal ready, last
        if not ready:
            ready = True
            notifier.ready(status)
        notifier.watchdog(now)
        modes = tuple((s.safety.mode, s.safety.reason) for s in multi.services)
        if modes != last:
            last = modes
            notifier.status("; ".join(f"{s.device_id} {m.name} ({r.name})"
                                      for s, (m, r) in zip(multi.services, modes, strict=True))
                            + f"; {status}")

    multi.on_period = on_period
