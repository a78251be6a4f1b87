"""The device's mode state machine (docs/device.md, safety rules), pure: time is always passed in.

Modes and reasons (pi_thimble.protocol.Mode / ModeReason):

========  ==================  =====================================================
mode      reason              when / what the platform does
========  ==================  =====================================================
INIT      STARTUP             after start, until the first valid command; safe pose
ACTIVE    NONE                valid commands arrive; the (limited) command is driven
SAFE      WATCHDOG            no valid command for ``watchdog_s`` (or the command's
                              ttl, if shorter); ramps to the safe pose in
                              ``safe_ramp_s``; ACTIVE again on the next valid command
SAFE      FORCE_CAP           measured force above the cap; retracts (ramp to safe
                              pose); ACTIVE again once the force stayed below
                              ``force_release_ratio`` × cap for ``force_hold_s`` and
                              commands are fresh
FAULT     BUS_ERROR |         a hardware error; safe pose attempted; a retry is due
          ADC_OPEN_CIRCUIT |  after each delay of ``retry_backoff_s`` (the last one
          SERVO_FAULT         repeats); a good retry leaves FAULT without a restart; a
                              fault within ``backoff_reset_s`` of a recovery continues
                              the backoff (a flapping fault is retried ever less often)
SAFE      SHUTDOWN            SIGTERM/SIGINT: safe pose, then the hardware released;
                              terminal
========  ==================  =====================================================

The safe pose is α = β = 0 (level), d = 0 (no pressure on the finger).
"""

from __future__ import annotations

from dataclasses import dataclass

from pi_thimble import defaults
from pi_thimble.protocol import Mode, ModeReason

Pose = tuple[float, float, float]  #: (α [rad], β [rad], d [m])
SAFE_POSE: Pose = (0.0, 0.0, 0.0)
FAULT_REASONS = (ModeReason.BUS_ERROR, ModeReason.ADC_OPEN_CIRCUIT, ModeReason.SERVO_FAULT)


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the machine (from the config's [safety] and [limits])."""

    watchdog_s: float = defaults.WATCHDOG_S  #: [s]
    safe_ramp_s: float = defaults.SAFE_RAMP_S  #: [s], ≤ 0.1
    force_cap: float = 5.0  #: [N]
    force_release_ratio: float = defaults.FORCE_RELEASE_RATIO  #: [-]
    force_hold_s: float = defaults.FORCE_HOLD_S  #: [s]
    retry_backoff_s: tuple[float, ...] = defaults.RETRY_BACKOFF_S  #: [s]
    backoff_reset_s: float = 5.0  #: a fault this soon after a recovery keeps backing off [s]


@dataclass(frozen=True)
class Output:
    """What the device should do now."""

    mode: Mode
    reason: ModeReason
    pose: Pose  #: the pose to drive [rad, rad, m]
    force_cap_hit: bool  #: the cap tripped and has not cleared yet
    changed: bool  #: mode or reason changed since the previous output


_new = object.__new__


def _lerp(a: Pose, b: Pose, w: float) -> Pose:
    return (a[0] + (b[0] - a[0]) * w, a[1] + (b[1] - a[1]) * w, a[2] + (b[2] - a[2]) * w)


class SafetyMachine:
    """Mode, reason and output pose from events; every method takes ``now`` [s, monotonic]."""

    def __init__(self, params: SafetyParams, now: float) -> None:
        self.p = params
        self.mode = Mode.INIT
        self.reason = ModeReason.STARTUP
        self.watchdog_trips = 0
        self.force_cap_trips = 0
        self.fault_count = 0
        self._cmd_pose: Pose = SAFE_POSE
        self._cmd_deadline: float | None = None  # watchdog deadline of the last valid command
        self._ramp_from: Pose = SAFE_POSE
        self._ramp_t0 = now
        self._last_out: Pose = SAFE_POSE
        self._cap_hit = False
        self._below_since: float | None = None
        self._retry_at: float | None = None
        self._retry_n = 0
        self._recovered_at = -float("inf")
        self._reported: tuple[Mode, ModeReason] | None = None
        #: the pose actually driven, set by the device loop; a safe ramp starts from it
        self.applied: Pose | None = None

    # -- events ----------------------------------------------------------------------------

    def command(self, now: float, pose: Pose, ttl: float | None = None, *,
                since: float | None = None) -> None:
        """A valid (accepted and limited) command is in force: its pose becomes the target,
        held for min(watchdog_s, ttl) from ``since`` (its arrival; default ``now``)."""
        self._cmd_pose = pose
        hold = self.p.watchdog_s if ttl is None else min(self.p.watchdog_s, ttl)
        self._cmd_deadline = (now if since is None else since) + hold
        self._evaluate(now)

    def force(self, now: float, force_n: float) -> None:
        """The measured finger force [N]: checks the cap and its release."""
        if self.mode == Mode.FAULT or self.reason == ModeReason.SHUTDOWN:
            return
        if force_n > self.p.force_cap:
            self._below_since = None
            if not self._cap_hit:
                self._cap_hit = True
                self.force_cap_trips += 1
                self._enter(now, Mode.SAFE, ModeReason.FORCE_CAP)
            return
        if self._cap_hit:
            if force_n < self.p.force_release_ratio * self.p.force_cap:
                if self._below_since is None:
                    self._below_since = now
            else:
                self._below_since = None
        self._evaluate(now)

    def hardware_error(self, now: float, reason: ModeReason) -> None:
        """A bus/ADC/servo error: FAULT with ``reason`` and the next retry scheduled."""
        if reason not in FAULT_REASONS:
            raise ValueError(f"hardware_error reason {reason!r}; allowed: {FAULT_REASONS}")
        if self.reason == ModeReason.SHUTDOWN:
            return
        if self.mode != Mode.FAULT:
            self.fault_count += 1
            # a fault that comes back soon after a recovery (flapping) keeps backing off
            recent = now - self._recovered_at < self.p.backoff_reset_s
            self._retry_n = self._retry_n + 1 if recent else 0
            self._enter(now, Mode.FAULT, reason)
        else:
            self.reason = reason
            self._retry_n += 1
        delays = self.p.retry_backoff_s
        self._retry_at = now + delays[min(self._retry_n, len(delays) - 1)]

    def hardware_ok(self, now: float) -> None:
        """A retry (or a normal cycle) succeeded: leave FAULT without a restart."""
        if self.mode != Mode.FAULT:
            return
        self._retry_at = None
        self._recovered_at = now
        self._cap_hit = False
        self._enter(now, Mode.SAFE, ModeReason.WATCHDOG)
        self._evaluate(now)

    def shutdown(self, now: float) -> None:
        """SIGTERM/SIGINT: go to the safe pose for good."""
        self._enter(now, Mode.SAFE, ModeReason.SHUTDOWN)

    # -- queries ---------------------------------------------------------------------------

    def retry_due(self, now: float) -> bool:
        """True when in FAULT and the backoff delay has passed."""
        return self.mode == Mode.FAULT and self._retry_at is not None and now >= self._retry_at

    def next_event(self) -> float | None:
        """The next time [s] at which the output may change without an event."""
        if self.mode == Mode.ACTIVE:
            return self._cmd_deadline
        if self.mode == Mode.FAULT:
            return self._retry_at
        if self.mode == Mode.SAFE and self.p.safe_ramp_s > 0.0:
            return self._ramp_t0 + self.p.safe_ramp_s
        return None

    def commands_fresh(self, now: float) -> bool:
        """A valid command arrived within its watchdog time."""
        return self._cmd_deadline is not None and now <= self._cmd_deadline

    def output(self, now: float) -> Output:
        """Evaluate timeouts and return mode, reason and the pose to drive now."""
        self._evaluate(now)
        if self.mode == Mode.ACTIVE:
            pose = self._cmd_pose
        elif self.mode == Mode.INIT:
            pose = SAFE_POSE
        else:  # SAFE, FAULT: ramp from where we were to the safe pose
            ramp = self.p.safe_ramp_s
            w = 1.0 if ramp <= 0.0 else min(1.0, max(0.0, (now - self._ramp_t0) / ramp))
            pose = SAFE_POSE if w >= 1.0 - 1e-9 else _lerp(self._ramp_from, SAFE_POSE, w)
        self._last_out = pose
        key = (self.mode, self.reason)
        changed = key != self._reported
        self._reported = key
        # Output is frozen: filled in one dict update (this runs for every command and period)
        out = _new(Output)
        out.__dict__.update(mode=self.mode, reason=self.reason, pose=pose,
                            force_cap_hit=self._cap_hit, changed=changed)
        return out

    # -- internals -------------------------------------------------------------------------

    def _enter(self, now: float, mode: Mode, reason: ModeReason) -> None:
        if mode in (Mode.SAFE, Mode.FAULT) and self.mode not in (Mode.SAFE, Mode.FAULT):
            if self.applied is not None:
                a = self.applied  # a plain tuple (the device sets a kinematics.Pose)
                self._ramp_from = (a[0], a[1], a[2])
            else:
                self._ramp_from = self._cmd_pose if self.mode == Mode.ACTIVE else self._last_out
            self._ramp_t0 = now
        elif mode in (Mode.SAFE, Mode.FAULT) and self.mode in (Mode.SAFE, Mode.FAULT):
            # already ramping or at rest: keep ramping from where the output is now
            ramp = self.p.safe_ramp_s
            w = 1.0 if ramp <= 0.0 else min(1.0, max(0.0, (now - self._ramp_t0) / ramp))
            if w < 1.0:
                self._ramp_from = _lerp(self._ramp_from, SAFE_POSE, w)
                self._ramp_t0 = now
        self.mode = mode
        self.reason = reason

    def _evaluate(self, now: float) -> None:
        if self.mode == Mode.FAULT or self.reason == ModeReason.SHUTDOWN:
            return
        if self._cap_hit:
            if self._below_since is None or now - self._below_since < self.p.force_hold_s:
                return
            self._cap_hit = False
            self._below_since = None
            if not self.commands_fresh(now):
                self._enter(now, Mode.SAFE, ModeReason.WATCHDOG)
                return
        fresh = self.commands_fresh(now)
        if fresh and self.mode != Mode.ACTIVE:
            self.mode = Mode.ACTIVE
            self.reason = ModeReason.NONE
        elif not fresh and self.mode == Mode.ACTIVE:
            self.watchdog_trips += 1
            # the ramp starts at the deadline, even when evaluated late, so the safe pose is
            # commanded no later than deadline + safe_ramp_s
            t0 = self._cmd_deadline if self._cmd_deadline is not None else now
            self._enter(min(now, t0), Mode.SAFE, ModeReason.WATCHDOG)
