"""The device loop: force in, State out, commands to the servos, safety always.

The loop thread runs the periods. Every period (``rates.loop_hz`` on the monotonic clock,
sleeping to absolute deadlines) it reads the oversampled FSR divider, filters the force
(:mod:`pi_thimble.fsr`), corrects it for the FSR's creep and hysteresis
(:mod:`pi_thimble.force_observer`), updates the safety machine (:mod:`pi_thimble.safety`),
drives the servos and publishes one State on every link. A command does not wait for the
next period: the link's receive thread checks it (:mod:`pi_thimble.acceptance`), limits it
(:mod:`pi_thimble.limits`) and drives the servos at once, under the lock the loop holds for each
period, so hardware access never overlaps. The loop also wakes exactly at the watchdog deadline
and publishes a State at once whenever the mode changes.

Freshness: the device draws a random *epoch* (u32) at start and again after every idle spell
(``safety.resync_s`` without an accepted command); every State and Info carries it and every
Command must echo it (acceptance: ``WRONG_EPOCH`` otherwise), so nothing recorded before a
restart or an idle spell is accepted after it.

The command in force: an accepted command that did not go into the series in control (an
outlier, :attr:`pi_thimble.acceptance.Accepted.in_control`), or one of that series with a
shorter hold than its predecessor, is applied for its own hold (min(watchdog, ttl)); when that
ends before the hold of the controlling series' last command, the device goes back to that
command instead of tripping the watchdog. So a short ttl expires only its own command.

Path of a command to a servo: acceptance → limit_pose (workspace, saturation flagged) →
safety machine (mode, safe ramp) → rate_limit_pose (ACTIVE only; the safe ramp has its own,
bounded duration) → inverse kinematics → limit_pulses (pulse bounds) → driver.

Hardware errors: a BusError on the ADC is FAULT/BUS_ERROR; on the servos FAULT/SERVO_FAULT; the
divider reading "open" for ``OPEN_CIRCUIT_S`` while the platform is pressed by at least
``OPEN_CIRCUIT_D_M`` is FAULT/ADC_OPEN_CIRCUIT. In FAULT the loop keeps publishing State and
retries (read the ADC, check the servo chip, write the safe pose) with backoff; a good retry
leaves FAULT without a restart.

Shutdown (:meth:`DeviceService.request_stop`, called from SIGTERM/SIGINT handlers): mode
SAFE/SHUTDOWN, ramp to the safe pose while still publishing, then release the servos
(unpowered), publish one last State with pulses 0 (the release) and return; the caller
closes links and hardware.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import math
import os
import secrets
import sys
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from pi_thimble import __version__, acceptance, kinematics, limits
from pi_thimble.acceptance import Accepted, AcceptState
from pi_thimble.config import Config
from pi_thimble.errors import BusError, DriverError
from pi_thimble.force_loop import ForceLoop
from pi_thimble.force_observer import ForceObserver
from pi_thimble.fsr import (
    ForceEstimator,
    ForceReading,
    FsrCalibration,
    FsrStatus,
    force_from_volts,
    lowpass_step,
)
from pi_thimble.hardware import Hardware
from pi_thimble.links.base import Link
from pi_thimble.protocol import (
    N_REJECT,
    PROTOCOL_VERSION,
    Calibration,
    Command,
    CommandMode,
    Info,
    Limits,
    Mode,
    ModeReason,
    Reject,
    State,
    StateFlags,
)
from pi_thimble.safety import SAFE_POSE, Output, SafetyMachine, SafetyParams

log = logging.getLogger(__name__)

OPEN_CIRCUIT_S = 0.3  #: divider reads open this long while pressed → ADC_OPEN_CIRCUIT [s]
OPEN_CIRCUIT_D_M = 0.003  #: …with the applied d at least this (or 0.6·d_max if less) [m]
SERVO_CHECK_S = 1.0  #: how often the servo chip is asked whether it is still there [s]
REFRESH_S = 1.0  #: unchanged pulses are re-sent at least this often [s]
POLL_S = 0.1  #: hardware housekeeping (emulator fault switches) period [s]
MAX_JITTER_SAMPLES = 1 << 20
#: timer slack of the loop thread [ns]: Linux lets a normal thread's timed waits end up to
#: 50 µs late by default (SCHED_FIFO threads have none); prctl(PR_SET_TIMERSLACK) needs no root
TIMER_SLACK_NS = 1
_PR_SET_TIMERSLACK = 29
#: the interpreter's thread switch interval in a device service [s]: a thread that waits for
#: the GIL forces a switch after this long (CPython's default is 5 ms). The loop thread takes
#: the GIL back after every State it publishes (Zenoh releases it); with a receive thread busy
#: with a flood of frames, each such wait could last the whole interval, several per period.
SWITCH_INTERVAL_S = 0.0005
#: the shortest time between two commands driven to the servos [s]: a command accepted sooner
#: after the last driven one waits (the newest of such replacing the one before) until this
#: has passed, or the next period, whichever comes first. A host at up to 1 kHz is never held
#: up; a flood of valid frames costs at most 1000 drives per second, not one per frame.
MIN_DRIVE_S = 0.001
_FSR_INVALID = int(FsrStatus.INVALID)
_FSR_OPEN = int(FsrStatus.OPEN)
#: every combination of the State's condition bits, indexed by
#: saturated | force_cap_hit << 1 | feedback_stale << 2 | calibrated << 3
_FLAG_TABLE: tuple[StateFlags, ...] = tuple(
    StateFlags((StateFlags.SATURATED if i & 1 else 0) | (StateFlags.FORCE_CAP_HIT if i & 2 else 0)
               | (StateFlags.FEEDBACK_STALE if i & 4 else 0)
               | (StateFlags.CALIBRATED if i & 8 else 0))
    for i in range(16))


def new_epoch(previous: int = 0) -> int:
    """A random device epoch: a u32, never 0 (a command's "unknown") nor ``previous``."""
    while True:
        e = secrets.randbits(32)
        if e and e != previous:
            return e


@dataclass(frozen=True)
class _Pending:
    """An accepted command waiting for its drive (:data:`MIN_DRIVE_S`); ``n`` its number in
    the order of acceptance."""

    n: int
    cmd: Command
    t_rx: float
    in_control: bool


@dataclass(frozen=True)
class _Held:
    """An applied command and its hold: the limited pose, arrival and deadline [s]."""

    cmd: Command
    t_rx: float
    pose: kinematics.Pose
    deadline: float


class DeviceProbe(Protocol):
    """Time stamps of the command path for the latency benchmark (``pi_thimble.latency``):
    the service calls these, when :attr:`DeviceService.probe` is set, on the thread that
    runs the step. Nothing is called while no probe is set."""

    def command_locked(self) -> None:
        """A received command is being handled, under the service's lock."""

    def ik_started(self) -> None:
        """The inverse kinematics of a new pose begins."""

    def ik_done(self) -> None:
        """... and is done (pulses known, not yet written)."""


@dataclass(frozen=True)
class LoopStats:
    """Counters of the loop since start."""

    periods: int
    overruns: int
    commands_applied: int
    rejected: tuple[int, ...]  #: acceptance rejections by Reject (links' own not included)
    watchdog_trips: int
    faults: int


class DeviceService:
    """The device loop over one :class:`Hardware` and any number of links.

    ``clock`` is the monotonic clock [s] (``time.monotonic``); ``calibration`` the FSR
    calibration (None: the nominal one, flagged as not calibrated).
    """

    def __init__(self, cfg: Config, hardware: Hardware,
                 calibration: FsrCalibration | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.hw = hardware
        self.clock = clock
        self.period = 1.0 / cfg.rates.loop_hz
        self.device_id = cfg.device.id
        self.calibration = calibration if calibration is not None else FsrCalibration(
            r_m_ohm=cfg.fsr.r_m_ohm, v_supply=cfg.fsr.v_supply)
        self.links: list[Link] = []
        lim = cfg.limits
        self.limits = lim
        self.safety = SafetyMachine(SafetyParams(
            watchdog_s=cfg.safety.watchdog_s, safe_ramp_s=cfg.safety.safe_ramp_s,
            force_cap=lim.force_cap_n, force_release_ratio=cfg.safety.force_release_ratio,
            force_hold_s=cfg.safety.force_hold_s, retry_backoff_s=cfg.safety.retry_backoff_s,
        ), clock())
        self.estimator = ForceEstimator(self.calibration,
                                        tau_s=1.0 / (2.0 * math.pi * cfg.fsr.filter_hz))
        self.geometry_hash = kinematics.geometry_hash(cfg.geometry)
        #: held by whoever touches the hardware or the loop's state: the loop thread for a
        #: period, a link's receive thread while it applies a command
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._accept = AcceptState()
        #: guards the acceptance state; taken before (never inside) the loop's lock
        self._accept_lock = threading.Lock()
        #: the device epoch every command must echo (new at start and after an idle spell)
        self.epoch = new_epoch()
        self._epochs = 1  #: epochs drawn so far
        self._new_series = 0  #: command series started after the first (restarts, outliers)
        #: the last command of the series in control with the latest hold (fallback target)
        self._ctl: _Held | None = None
        self._cmd_deadline = -math.inf  #: hold of the command in force [s]
        self.fallbacks = 0  #: times the device went back to the controlling series' command
        self._accepted_n = 0  #: commands accepted so far (under the acceptance lock)
        self._driven_n = 0  #: the acceptance number of the last command driven (loop's lock)
        self._t_driven = -math.inf  #: when it was driven [s]
        #: the newest accepted command not driven yet (set by a receive thread without the
        #: loop's lock: one attribute store; taken by whoever holds the loop's lock)
        self._pending: _Pending | None = None
        self.coalesced = 0  #: accepted commands replaced by a newer one before their drive
        self._rejected = [0] * N_REJECT
        self._seq = 0
        self._periods = 0
        self._overruns = 0
        self._applied_cmds = 0
        self.jitter_s = array("d")  #: lateness of each period start [s]
        # what is driven
        self._target: kinematics.Pose = kinematics.Pose(*SAFE_POSE)  # limited command pose
        self._cmd: Command | None = None
        self._cmd_rx = 0.0
        #: FORCE mode: the regulator on the force estimate (pi_thimble.force_loop)
        self.force_loop = ForceLoop()
        self._force_paused = False
        #: the force estimate: the FSR corrected for its creep and hysteresis by the
        #: platform's displacement (pi_thimble.force_observer)
        self.observer = ForceObserver()
        #: the servo chip's pulse step [µs]: the three channels are rounded to it jointly
        self._pulse_step = hardware.pulse_step_us
        self._applied = kinematics.Pose(*SAFE_POSE)
        self._t_drive = clock()
        self._pulses: tuple[float, float, float] = self._pulses_for(self._applied)[0]
        self._sent_pulses: tuple[float, float, float] | None = None
        self._t_sent = -math.inf
        self._saturated = False
        self._servo_ok = True
        # what is measured
        self._force = 0.0  #: the force estimate [N] (State.force, FORCE mode, safety)
        self._fsr_force = 0.0  #: the FSR's own filtered reading [N] (safety)
        self._adc_raw = 0
        self._feedback_stale = True
        self._open_since: float | None = None
        self._t_last_read: float | None = None
        self._volts: list[float] = []
        self._out: Output = self.safety.output(clock())
        self._t_check = clock()
        self._t_poll = clock()
        self._rt_done = False
        #: applied displacement from which an "open" divider counts as a fault [m]
        self._open_d = min(OPEN_CIRCUIT_D_M, 0.6 * lim.d_max_m)
        #: called on the loop thread at the end of every period with the period's time [s]
        #: (the systemd watchdog is fed from here: a hung loop stops feeding it)
        self.on_period: Callable[[float], None] | None = None
        #: called on the receiving thread right after an accepted command has been driven to
        #: the servos, with the command and the time after the write [s] (benchmarks)
        self.on_command_applied: Callable[[Command, float], None] | None = None
        #: the latency benchmark's stamps of the command path (:class:`DeviceProbe`)
        self.probe: DeviceProbe | None = None
        # --- duplicate ids (pi_thimble.rig_guard): while another live service has this id,
        # every command is refused (counted WRONG_DEVICE) and the watchdog keeps it SAFE ---
        self.clash: str | None = None
        # --- end duplicate ids ---

    # ------------------------------------------------------------------ links

    def attach(self, link: Link) -> None:
        """Add a link; its commands and info requests reach this service."""
        link.on_message = self.on_message
        link.info_provider = self.info
        self.links.append(link)

    def on_message(self, msg: object) -> None:
        """Called on a link's receive thread: a command is checked (acceptance, under this
        thimble's own acceptance lock: a rejected frame never waits for, nor holds up, the
        loop or another thimble of the same service), then limited and driven to the servos
        right here under the loop's lock (no wait for the next period, no extra wake-up of the
        loop thread). Info requests are answered by the links themselves."""
        if not isinstance(msg, Command):
            return
        t_rx = self.clock()
        with self._accept_lock:  # one command at a time, accepted and applied in order
            r = self._accept_command(msg, t_rx)
            if r is None:
                return
            self._accepted_n += 1
            item = _Pending(self._accepted_n, msg, t_rx, r.in_control)
            old = self._pending
            if old is not None and old.n > self._driven_n:  # replaced before its drive
                self.coalesced += 1
            self._pending = item
            if t_rx - self._t_driven < MIN_DRIVE_S:  # driven < 1 ms ago: the loop drives it
                return
            with self._lock:
                if self.probe is not None:
                    self.probe.command_locked()
                self._drive_command(item, self.clock())

    def _drive_command(self, item: _Pending, now: float) -> None:
        """Drive an accepted command (the caller holds the loop's lock), unless a command
        accepted after it was driven already."""
        if item.n <= self._driven_n:
            return
        self._driven_n = item.n
        self._t_driven = now
        self._apply(item.cmd, item.t_rx, now, in_control=item.in_control)

    def _drive_pending(self, now: float) -> None:
        """The loop's part of :data:`MIN_DRIVE_S`: drive the command left waiting."""
        item = self._pending
        if item is not None and item.n > self._driven_n:
            self._drive_command(item, now)

    def next_event(self) -> float | None:
        """The next time [s] the loop must wake besides its period: the safety machine's next
        event, or the drive of a command left waiting."""
        ev = self.safety.next_event()
        item = self._pending
        if item is not None and item.n > self._driven_n:
            due = self._t_driven + MIN_DRIVE_S
            return due if ev is None else min(ev, due)
        return ev

    def info(self) -> Info:
        """This device's Info (answers InfoRequest; safe to call from any thread)."""
        c, lim = self.calibration, self.limits
        return Info(
            device_id=self.device_id, name=self.cfg.device.name,
            firmware_version=__version__, protocol_version=PROTOCOL_VERSION,
            calibration=Calibration(a=c.a, n=c.n, break_force=c.break_force_n, r_m=c.r_m_ohm,
                                    v_supply=c.v_supply),
            limits=Limits(tilt_max=lim.tilt_max_rad, d_max=lim.d_max_m,
                          force_cap=lim.force_cap_n, pulse_min_us=lim.pulse_min_us,
                          pulse_max_us=lim.pulse_max_us),
            geometry_hash=self.geometry_hash, rate_hz=self.cfg.rates.loop_hz,
            watchdog_s=self.cfg.safety.watchdog_s, epoch=self.epoch,
        )

    # ------------------------------------------------------------------ control

    def request_stop(self) -> None:
        """Ask the loop to shut down (safe from signal handlers and other threads)."""
        self._stop.set()
        self._wake.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stats(self) -> LoopStats:
        # a command replaced by a newer one within MIN_DRIVE_S counts as applied: it was
        # accepted and in force, for no time
        return LoopStats(self._periods, self._overruns, self._applied_cmds + self.coalesced,
                         tuple(self._rejected), self.safety.watchdog_trips,
                         self.safety.fault_count)

    def run(self, duration: float | None = None, shutdown: bool = True) -> None:
        """Run until request_stop() (or ``duration`` [s]), then shut down safely.

        ``shutdown=False`` returns after ``duration`` without the shutdown sequence, so that
        run() can be called again (benchmarks: warm-up, then a measured window).
        """
        self._set_realtime()
        set_timer_slack()
        set_switch_interval()
        # Everything allocated so far (modules, drivers, sessions) lives for the whole run:
        # keep it out of the cyclic collector so a full collection never stalls a period.
        gc.collect()
        gc.freeze()
        clock = self.clock
        t0 = clock()
        t_end = math.inf if duration is None else t0 + duration
        self._drive(t0, force_write=True)
        t_next = t0
        period = self.period
        while not self._stop.is_set():
            now = clock()
            if now >= t_end:
                break
            if now < t_next:
                ev = self.next_event()
                wake_at = t_next if ev is None or ev <= now else min(t_next, ev)
                self._wake.wait(max(0.0, wake_at - now))
                self._wake.clear()
                now = clock()
            with self._lock:
                if now >= t_next:
                    late = now - t_next
                    if len(self.jitter_s) < MAX_JITTER_SAMPLES:
                        self.jitter_s.append(late)
                    if late >= period:
                        missed = int(late / period)
                        self._overruns += missed
                        t_next += missed * period
                    self._tick(now)
                    t_next += period
                else:  # woken for a safety event (watchdog deadline, end of a ramp)
                    self._update_safety(now)
        if shutdown or self._stop.is_set():
            self._shutdown()

    def _set_realtime(self) -> None:
        """SCHED_FIFO for this (the loop's) thread when configured; a warning if not allowed."""
        prio = self.cfg.rates.realtime_priority
        if prio <= 0 or self._rt_done:
            return
        self._rt_done = True
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # this thread only
            log.info("loop thread runs SCHED_FIFO priority %d", prio)
        except (OSError, AttributeError) as exc:
            log.warning("rates.realtime_priority = %d not applied (%s): needs CAP_SYS_NICE or "
                        "LimitRTPRIO in the systemd unit", prio, exc)

    # ------------------------------------------------------------------ one period

    def _tick(self, now: float) -> None:
        self._periods += 1
        self._renew_epoch_if_idle(now)
        self._drive_pending(now)
        self._fall_back(now)
        self._read_force(now)
        if self.safety.retry_due(now):
            self._retry(now)
        if now - self._t_check >= SERVO_CHECK_S and self.safety.mode != Mode.FAULT:
            self._t_check = now
            try:
                self.hw.check()
            except (BusError, DriverError) as exc:
                self._hw_error(now, ModeReason.SERVO_FAULT, exc)
        if now - self._t_poll >= POLL_S:
            self._t_poll = now
            self.hw.poll(now)
        self._force_mode_step(now)
        self._update_safety(now, publish_change=False)
        self._publish(now)
        if self.on_period is not None:
            self.on_period(now)

    def _read_force(self, now: float) -> None:
        volts = self._volts
        volts.clear()
        try:
            self._adc_raw = self.hw.read_volts(volts)
        except (BusError, DriverError) as exc:
            self._feedback_stale = True
            self._hw_error(now, ModeReason.BUS_ERROR, exc)
            return
        dt = self.period if self._t_last_read is None else now - self._t_last_read
        self._t_last_read = now
        r = self._estimate(volts, dt)
        f_fsr = r.force_n
        f = self.observer.update(dt, f_fsr, self._applied.d, self.force_loop.k_hat)
        status = int(r.status)  # plain int bit tests (IntFlag's & builds a new flag each time)
        self._feedback_stale = not math.isfinite(f) or bool(status & _FSR_INVALID)
        self._force = f if math.isfinite(f) else 0.0
        self._fsr_force = f_fsr if math.isfinite(f_fsr) else 0.0
        if self.safety.mode == Mode.FAULT:
            return
        if status & _FSR_OPEN and self._applied.d >= self._open_d:
            if self._open_since is None:
                self._open_since = now
            elif now - self._open_since >= OPEN_CIRCUIT_S:
                self._open_since = None
                self._hw_error(now, ModeReason.ADC_OPEN_CIRCUIT,
                               "divider reads open while the platform presses")
                return
        else:
            self._open_since = None
        # the cap holds on the estimate and on the FSR's own reading, whichever is higher
        self.safety.force(now, max(f, f_fsr) if math.isfinite(f) else math.inf)

    def _estimate(self, volts: list[float], dt: float) -> ForceReading:
        """Oversampled median → force (fsr.force_from_volts) → low-pass (fsr.lowpass_step).

        The same steps as fsr.ForceEstimator.update with the median taken in plain Python,
        which is several times cheaper than numpy's for a handful of samples.
        """
        xs = sorted(v for v in volts if math.isfinite(v))
        n = len(xs)
        if n == 0:
            v_med = math.nan
        elif n % 2:
            v_med = xs[n // 2]
        else:
            v_med = 0.5 * (xs[n // 2 - 1] + xs[n // 2])
        reading = force_from_volts(v_med, self.calibration)
        est = self.estimator
        est.force_n = lowpass_step(est.force_n, reading.force_n, dt, est.tau_s)
        est.last = ForceReading(est.force_n, reading.raw_force_n, reading.resistance_ohm,
                                reading.conductance_s, reading.status)
        return est.last

    def _retry(self, now: float) -> None:
        """FAULT: try the hardware again (ADC read, servo check, safe pose)."""
        volts: list[float] = []
        try:
            self.hw.read_volts(volts)
            self.hw.recover()
            self._write(tuple(self._pulses_for(kinematics.Pose(*SAFE_POSE))[0]), now,
                        force=True)
        except (BusError, DriverError) as exc:
            reason = self.safety.reason
            log.info("retry failed (%s): %s", reason.name, exc)
            self.safety.hardware_error(now, reason)
            return
        log.warning("hardware answers again: leaving FAULT (%s)", self.safety.reason.name)
        self._servo_ok = True
        self._open_since = None
        self.estimator.reset()
        self.observer.reset()
        self._t_last_read = None
        self.safety.hardware_ok(now)

    def _hw_error(self, now: float, reason: ModeReason, exc: object) -> None:
        """Enter FAULT with the first cause; later errors while in FAULT keep that reason."""
        if reason == ModeReason.SERVO_FAULT:
            self._servo_ok = False
        if self.safety.mode == Mode.FAULT:
            return
        log.error("hardware error → FAULT/%s: %s", reason.name, exc)
        self.safety.hardware_error(now, reason)

    # ------------------------------------------------------------------ commands

    def _renew_epoch_if_idle(self, now: float) -> None:
        """After an idle spell (``resync_s`` without an accepted command) every series is
        forgotten and a new epoch drawn: nothing sent before the spell is accepted after it."""
        cur = self._accept.current
        if cur is None or now - cur.t_rx <= self.cfg.safety.resync_s:
            return
        # the loop holds the loop's lock here: never wait for the acceptance lock (a command
        # being handled holds it and waits for the loop's lock); the next period tries again
        if not self._accept_lock.acquire(blocking=False):
            return
        try:
            cur = self._accept.current
            if cur is None or now - cur.t_rx <= self.cfg.safety.resync_s:
                return
            old, self.epoch = self.epoch, new_epoch(self.epoch)
            self._epochs += 1
            self._accept = AcceptState()
        finally:
            self._accept_lock.release()
        self._ctl = None
        if self._epochs <= 10 or self._epochs % 1000 == 0:
            log.info("thimble %d: no command accepted for %.2f s: new epoch %#010x (was "
                     "%#010x; %d so far)", self.device_id, now - cur.t_rx, self.epoch, old,
                     self._epochs)

    def _fall_back(self, now: float) -> None:
        """The command in force has outlived its hold while the controlling series' last
        command still holds: that one is in force again (a short ttl or an outlier expires
        only itself, never the host's still-valid command)."""
        ctl = self._ctl
        if ctl is None or ctl.cmd is self._cmd or now <= self._cmd_deadline:
            return
        if now > ctl.deadline:
            self._ctl = None
            return
        self._cmd, self._cmd_rx, self._cmd_deadline = ctl.cmd, ctl.t_rx, ctl.deadline
        self._target = ctl.pose
        self.fallbacks += 1
        self.safety.command(now, ctl.pose, ttl=ctl.cmd.ttl, since=ctl.t_rx)

    def _hold(self, ttl: float) -> float:
        """How long a command holds after its arrival [s]: min(watchdog, ttl)."""
        return min(self.cfg.safety.watchdog_s, ttl)

    def _accept_command(self, cmd: Command, t_rx: float) -> Accepted | None:
        """Acceptance of one received command (the caller holds the acceptance lock): the
        new acceptance state, or None with the rejection counted."""
        if self.clash is not None:  # duplicate ids: another live thimble has this id
            self._rejected[int(Reject.WRONG_DEVICE)] += 1
            return None
        r = acceptance.check(cmd, t_rx, self.device_id, self._accept, epoch=self.epoch,
                             resync_s=self.cfg.safety.resync_s)
        if isinstance(r, Accepted):
            if r.new_series and self._accept.current is not None:
                self._new_series += 1
                if self._new_series <= 10 or self._new_series % 1000 == 0:
                    log.info("command series %d: seq %d, t_host %.3f (the previous series "
                             "had seq %d, t_host %.3f)", self._new_series, cmd.seq, cmd.t_host,
                             self._accept.current.seq, self._accept.current.t_host)
            self._accept = r.state
            return r
        self._rejected[int(r)] += 1
        return None

    def _apply(self, cmd: Command, t_rx: float, now: float, in_control: bool = True) -> None:
        if acceptance.expired_at(cmd, t_rx, now):
            self._rejected[int(Reject.EXPIRED)] += 1
            return
        lr = limits.clip_pose(cmd.alpha, cmd.beta, cmd.d, self.limits)  # limit_pose's rules
        if lr is None:  # not finite: cannot happen after acceptance; counted, never applied
            self._rejected[int(Reject.NOT_FINITE)] += 1
            return
        a, b, d, reasons = lr
        if cmd.mode == CommandMode.FORCE:
            if self._cmd is None or self._cmd.mode != CommandMode.FORCE:
                self.force_loop.reset(self._applied.d)
            d = min(self.force_loop.d, self.limits.d_max_m)
        pose = kinematics.Pose(a, b, d)
        self._saturated = bool(reasons)
        deadline = t_rx + self._hold(cmd.ttl)
        self._cmd, self._cmd_rx, self._cmd_deadline = cmd, t_rx, deadline
        self._target = pose
        self._applied_cmds += 1
        ctl = self._ctl
        if in_control and (ctl is None or deadline >= ctl.deadline or now > ctl.deadline):
            self._ctl = _Held(cmd, t_rx, pose, deadline)
        self.safety.command(t_rx, pose, ttl=cmd.ttl)  # the watchdog counts from arrival
        self._update_safety(now)
        if self.on_command_applied is not None:
            self.on_command_applied(cmd, self.clock())

    def _force_mode_step(self, now: float) -> None:
        """FORCE commands: one period of the force regulator (pi_thimble.force_loop)."""
        cmd = self._cmd
        loop = self.force_loop
        if cmd is None or cmd.mode != CommandMode.FORCE:
            return
        if self.safety.mode != Mode.ACTIVE:
            if self.safety.reason != ModeReason.WATCHDOG:
                loop.reset(self._applied.d)  # force cap, fault: start again from the platform
                self._force_paused = False
            else:
                # a host that paused: the regulator is frozen and, when commands are fresh
                # again, resumes its last d (reached within the d rate limit) instead of
                # searching again from the safe pose
                self._force_paused = True
            return
        if self._force_paused:
            self._force_paused = False
            loop.resume(self._applied.d)
        lim = self.limits
        d_prev = loop.d
        force = math.nan if self._feedback_stale else self._force
        d = loop.step(self.period, force, cmd.force_target, lim.d_max_m, self._loop_cap())
        if d > d_prev and self._pulses_for(kinematics.Pose(self._target.alpha,
                                                           self._target.beta, d))[1]:
            loop.hold(d_prev)  # beyond the servos' travel at this tilt: no wind-up
            d = d_prev
        # The regulated d goes through the same pure limit as every command (NaN-proof).
        lr = limits.limit_pose(self._target.alpha, self._target.beta, d, lim)
        if lr.rejected:
            return
        self._target = kinematics.Pose(lr.alpha, lr.beta, lr.d)  # type: ignore[arg-type]
        self.safety.command(now, self._target, ttl=cmd.ttl, since=self._cmd_rx)

    def _loop_cap(self) -> float:
        """The cap the force loop regulates under [N, estimate]: the FSR reads the estimate
        times the observer's gain, and its own reading stays under the cap too."""
        return self.limits.force_cap_n / max(1.0, self.observer.gain)

    # ------------------------------------------------------------------ safety and drive

    def _update_safety(self, now: float, publish_change: bool = True) -> None:
        self._drive_pending(now)
        self._fall_back(now)
        prev = (self._out.mode, self._out.reason)
        self._drive(now)
        if publish_change and (self._out.mode, self._out.reason) != prev:
            self._publish(now)

    def _drive(self, now: float, force_write: bool = False) -> None:
        out = self.safety.output(now)
        self._out = out
        target = out.pose
        if type(target) is not kinematics.Pose:
            target = kinematics.Pose(*target)
        dt = now - self._t_drive
        if not dt > 0.0:  # max(0.0, dt)
            dt = 0.0
        self._t_drive = now
        if out.mode == Mode.ACTIVE:
            a, b, d, limited = limits.rate_limit_values(self._applied, target, self.limits, dt)
            pose = kinematics.Pose(a, b, d)
            if limited:
                self._saturated = True
        else:
            pose = target  # the safe ramp is already bounded (≤ safe_ramp_s)
        if pose != self._applied or self._sent_pulses is None:
            probe = self.probe
            if probe is not None:
                probe.ik_started()
            pulses, sat = self._pulses_for(pose)
            if probe is not None:
                probe.ik_done()
            self._pulses = pulses
            if sat and out.mode == Mode.ACTIVE:
                self._saturated = True
        self._applied = pose
        self.safety.applied = pose
        if out.mode == Mode.FAULT and not self._servo_ok:
            return  # do not hammer a failing servo bus; the retry writes the safe pose
        try:
            self._write(self._pulses, now, force=force_write)
        except (BusError, DriverError) as exc:
            self._hw_error(now, ModeReason.SERVO_FAULT, exc)

    def _pulses_for(self, pose: kinematics.Pose) -> tuple[tuple[float, float, float], bool]:
        lim = self.limits
        # plain-float IK (the same model as kinematics.inverse_kinematics, several times
        # cheaper per pose: it sits on every command's path to the servos)
        ik_pulses, in_range = kinematics.pulses_for_pose(self.cfg.geometry, pose.alpha,
                                                         pose.beta, pose.d)
        pr = limits.limit_pulses(ik_pulses, lim.pulse_min_us, lim.pulse_max_us)
        p = pr.pulses_us
        return (p[0], p[1], p[2]), pr.saturated or not in_range

    def _write(self, pulses: Sequence[float], now: float, force: bool = False) -> None:
        # what the chip sends: the widths rounded to its step, the three channels together
        # (the State keeps reporting the widths asked)
        lim = self.limits
        p = limits.round_pulses_jointly((pulses[0], pulses[1], pulses[2]), self._pulse_step,
                                        lim.pulse_min_us, lim.pulse_max_us)
        if not force and p == self._sent_pulses and now - self._t_sent < REFRESH_S:
            return
        self.hw.write_pulses(p)
        self._sent_pulses = p
        self._t_sent = now

    # ------------------------------------------------------------------ state

    def _flags(self) -> StateFlags:
        return _FLAG_TABLE[bool(self._saturated) | bool(self._out.force_cap_hit) << 1
                           | bool(self._feedback_stale) << 2
                           | bool(self.calibration.is_fitted) << 3]

    def rejected_totals(self) -> tuple[int, ...]:
        """Acceptance rejections plus every link's decode/role/device rejections."""
        tot = list(self._rejected)
        for link in self.links:
            counts = link.rejected_counts()
            if any(counts):
                for i, n in enumerate(counts):
                    tot[i] += n
        return tuple(tot)

    def state(self, now: float) -> State:
        """The State of this instant."""
        a = self._applied
        force = min(max(self._force, 0.0), 100.0)
        return State(
            device_id=self.device_id, seq=self._seq, t_device=now, force=force,
            adc_raw=self._adc_raw, alpha=a.alpha, beta=a.beta, d=a.d, pulses_us=self._pulses,
            mode=self._out.mode, reason=self._out.reason, rejected=self.rejected_totals(),
            watchdog_trips=self.safety.watchdog_trips, overruns=self._overruns,
            flags=self._flags(), force_target=self._force_target(),
            force_max=min(self.force_loop.force_max(self.limits.d_max_m, self._loop_cap()),
                          50.0),
            epoch=self.epoch,
        )

    def _force_target(self) -> float:
        """The set point regulated now [N]: FORCE mode while ACTIVE, else 0."""
        cmd = self._cmd
        if cmd is None or cmd.mode != CommandMode.FORCE or self._out.mode != Mode.ACTIVE:
            return 0.0
        return float(min(self.force_loop.set_point, 50.0))

    def _publish(self, now: float) -> None:
        st = self.state(now)
        self._seq = (self._seq + 1) & 0xFFFF_FFFF
        for link in self.links:
            try:
                link.send(st)
            except Exception as exc:  # noqa: BLE001 - a link problem must never stop the loop
                log.warning("%s: could not send State: %s", link.describe(), exc)
        self.hw.state_published(st.seq, now)  # the emulator's ground truth (never read here)

    # ------------------------------------------------------------------ shutdown

    def _shutdown(self) -> None:
        """Safe pose first (ramped, still publishing), then release the servos."""
        now = self.clock()
        log.info("shutting down: ramping to the safe pose")
        with self._lock:
            self.safety.shutdown(now)
        t_end = now + self.cfg.safety.safe_ramp_s + self.period
        while True:
            now = self.clock()
            with self._lock:
                self._drive(now)
                self._publish(now)
                if self._applied == kinematics.Pose(*SAFE_POSE) or now >= t_end:
                    break
            time.sleep(min(self.period, max(0.0, t_end - now)))
        with self._lock:
            try:
                self._write(self._pulses, now, force=True)
            except (BusError, DriverError) as exc:
                log.error("could not write the safe pose: %s", exc)
            self.hw.release()
            # the last State shows the release (pulses 0: the servos are unpowered)
            self._pulses = (0.0, 0.0, 0.0)
            self._publish(self.clock())
        log.info("servos released")


def set_switch_interval() -> None:
    """Shorten the interpreter's thread switch interval to :data:`SWITCH_INTERVAL_S` (a
    service's loop thread waits at most that long for the GIL after a blocking call)."""
    if sys.getswitchinterval() > SWITCH_INTERVAL_S:
        sys.setswitchinterval(SWITCH_INTERVAL_S)


def set_timer_slack() -> None:
    """Timer slack ``TIMER_SLACK_NS`` for the calling (the loop's) thread, Linux only; the
    loop's sleeps to absolute deadlines then end within a few µs of the deadline instead of
    up to 50 µs after it. Elsewhere (or if prctl fails) nothing changes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0) != 0:
            log.debug("prctl(PR_SET_TIMERSLACK) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        log.debug("timer slack not set: %s", exc)
