"""The teleoperation session's configuration: rates, watchdogs, filters and scalings (SI)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pi_thimble.defaults import COMMAND_TTL_S, WATCHDOG_S

from host.controller.team_controller import Gains

__all__ = ["SessionConfig", "KEEPALIVE_MAX_S"]

#: The longest keep-alive [s]: twice the devices' command watchdog, so that a hung loop still
#: lets the thimbles go SAFE within 150 ms of its last command.
KEEPALIVE_MAX_S = 2.0 * WATCHDOG_S


@dataclass(frozen=True)
class SessionConfig:
    """Rates, watchdogs, filters and scalings of a session (SI units)."""

    control_dt: float = 1e-3  # control period [s] (the team's dt must match)
    operator_rate_hz: float = 100.0  # forward mapping rate [Hz]
    thimble_rate_hz: float = 100.0  # backward mapping / thimble command rate [Hz]
    operator_timeout_s: float = 0.1  # operator sample older than this → freeze [s]
    thimble_stale_s: float = 0.15  # thimble state older than this → feedback lost [s]
    thimble_ttl_s: float = COMMAND_TTL_S  # command time-to-live [s]
    realtime: bool = True  # pace t to the wall clock
    #: with ``realtime``: a lag behind the wall clock up to this is jitter, made up in the
    #: next periods; a longer one is a stall, not made up (module doc of host.session.loop)
    jitter_s: float = 0.01
    duration_s: float | None = None  # stop at t = duration (None: operator done + settle)
    settle_s: float = 1.0  # run on after the operator says it is done [s]
    max_duration_s: float = 120.0  # hard stop [s] of a session without ``duration_s``
    velocity_cutoff_hz: float = 2.0  # cooperative fingertip-velocity low-pass [Hz]
    velocity_order: int = 4  # its order (Butterworth)
    relative_cutoff_hz: float = 2.0  # relative (aperture) low-pass [Hz]
    relative_order: int = 4
    engage_force_n: float = 5.0  # cooperative mapping engages above this squeeze [N]
    release_force_n: float = 2.0  # ... and releases below it [N]
    release_hold_s: float = 0.3  # ... held that long [s]
    s_h: float = 4.7 / 30.0  # force scaling of (31), rendered / robot
    k_t: float = 2e-3  # fingertip compliance [m/N]
    pad_offset_m: float = 5e-4  # platform travel before it touches the pad [m]
    pad_offset_ramp_n: float = 1.0  # rendered internal force over which it is ramped in [N]
    s_d: float | None = None  # motion scaling of (30) (None: r_o / r_vo at the start)
    rendering: str = "force"  # "force": FORCE commands closed on the FSR; "pose": open loop
    closing_band: float = 0.05  # closing scaled to 0 over the last 5 % below σ_max [-]
    closing_lead_s: float = 0.4  # ... judged on σ + σ̇·this (the squeeze lags the command) [s]
    squeeze_backoff: float = 0.001  # above σ_max: opening at this rate per N of excess [m/s/N]
    #: the closing command (30) turned into a pure squeeze (every pad along its own normal)
    #: as the low-passed squeeze rises to this; blended linearly below it (module doc of
    #: host.session.loop; grasp.as_pure_squeeze) [N]
    squeeze_shape_n: float = 1.5
    #: re-send thimble commands across loop stalls this long [s] (host.session.keepalive;
    #: 0: off; only with realtime). At most twice the devices' 50 ms watchdog, so that a hung
    #: loop lets them go SAFE within 150 ms
    keepalive_s: float = 0.05
    #: after a thimble's feedback comes back, its reported force_max is not taken for this
    #: long (a restarted device re-learns the finger and reports too little meanwhile, which
    #: made the squeeze governor open the grasp); the last maximum before the loss is kept [s]
    rejoin_hold_s: float = 0.5
    render_external: bool = False  # also render h_c^m (the load) on the fingers (31)
    load_compensation: bool = True  # feed the measured external wrench forward (see module)
    load_filter_hz: float = 20.0  # its first-order low-pass [Hz]
    load_ramp_s: float = 0.1  # its fade in/out when the clutch engages/releases [s]
    load_arm_speed: float = 1e-4  # ... armed once the commanded object speed exceeds this [m/s]
    record_hz: float = 200.0  # rate of /robots/* and /subtask/state in the recording [Hz]
    progress_hz: float = 4.0  # progress callback rate [Hz wall]
    gains: Gains = field(default_factory=Gains)

    def __post_init__(self) -> None:
        for name in ("control_dt", "operator_rate_hz", "thimble_rate_hz", "operator_timeout_s",
                     "thimble_stale_s", "thimble_ttl_s", "velocity_cutoff_hz",
                     "relative_cutoff_hz", "record_hz", "progress_hz", "max_duration_s",
                     "squeeze_shape_n"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SessionConfig.{name} = {v!r}; allowed: a finite number > 0")
        for name, rate in (("operator_rate_hz", self.operator_rate_hz),
                           ("thimble_rate_hz", self.thimble_rate_hz),
                           ("record_hz", self.record_hz)):
            div = 1.0 / (rate * self.control_dt)
            if abs(div - round(div)) > 1e-6 or round(div) < 1:
                raise ValueError(f"SessionConfig.{name} = {rate!r} Hz; allowed: a whole "
                                 f"divisor of the control rate {1 / self.control_dt:g} Hz")
        for name in ("velocity_order", "relative_order"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v > 8:
                raise ValueError(f"SessionConfig.{name} = {v!r}; allowed: an integer 1..8")
        if not 0 <= self.release_force_n < self.engage_force_n:
            raise ValueError(f"SessionConfig.release_force_n = {self.release_force_n!r}, "
                             f"engage_force_n = {self.engage_force_n!r}; allowed: "
                             "0 <= release < engage [N]")
        if self.rendering not in ("force", "pose"):
            raise ValueError(f"SessionConfig.rendering = {self.rendering!r}; allowed: "
                             "'force', 'pose'")
        if not (isinstance(self.rejoin_hold_s, int | float)
                and 0 <= self.rejoin_hold_s < math.inf):
            raise ValueError(f"SessionConfig.rejoin_hold_s = {self.rejoin_hold_s!r}; allowed: "
                             "a finite number >= 0 [s]")
        if not (isinstance(self.jitter_s, int | float) and 0 <= self.jitter_s < math.inf):
            raise ValueError(f"SessionConfig.jitter_s = {self.jitter_s!r}; allowed: a finite "
                             "number >= 0 [s]")
        if not (isinstance(self.keepalive_s, int | float)
                and 0 <= self.keepalive_s <= KEEPALIVE_MAX_S):
            raise ValueError(f"SessionConfig.keepalive_s = {self.keepalive_s!r}; allowed: 0 "
                             f"(off) to {KEEPALIVE_MAX_S:g} s, twice the devices' watchdog")
        if self.pad_offset_m < 0 or self.pad_offset_ramp_n <= 0:
            raise ValueError("SessionConfig.pad_offset_m must be >= 0 m and "
                             "pad_offset_ramp_n > 0 N")

    def divider(self, rate_hz: float) -> int:
        return int(round(1.0 / (rate_hz * self.control_dt)))
