"""The device service over the emulated thimble on a simulated clock: the force loop's rig."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from pi_thimble import config
from pi_thimble.device import DeviceService
from pi_thimble.hardware import open_hardware
from pi_thimble.protocol import Command, CommandMode, Mode


@dataclass
class Trace:
    t: list[float] = field(default_factory=list)
    force: list[float] = field(default_factory=list)  # measured (what the device regulates)
    true_force: list[float] = field(default_factory=list)  # the emulated pad's
    d: list[float] = field(default_factory=list)
    mode: list[Mode] = field(default_factory=list)
    force_max: list[float] = field(default_factory=list)
    force_target: list[float] = field(default_factory=list)


def rig_config(*, d_max_m: float = 0.010, seed: int = 0, **emu: float) -> config.Config:
    c = config.load()
    hw = dataclasses.replace(c.hardware, backend="emulated",
                             emulator=dataclasses.replace(c.hardware.emulator, seed=seed, **emu))
    lim = dataclasses.replace(c.limits, d_max_m=d_max_m)
    return dataclasses.replace(c, hardware=hw, limits=lim)


def run_force(cfg: config.Config, set_point, duration_s: float, *,
              during=None, send=None) -> tuple[Trace, DeviceService]:
    """FORCE commands every period with ``set_point(t)`` [N] for ``duration_s`` [s] of
    simulated time; ``during(t, device, emulator)`` is called each period (faults, fingers)."""
    now = [0.0]
    hw = open_hardware(cfg, clock=lambda: now[0])
    dev = DeviceService(cfg, hw, clock=lambda: now[0])
    period = dev.period
    tr = Trace()
    seq = 0
    try:
        for k in range(int(round(duration_s / period))):
            now[0] = k * period
            t = now[0]
            if during is not None:
                during(t, dev, hw.emulator)
            seq += 1
            if send is None or send(t):
                dev.on_message(Command(device_id=cfg.device.id, seq=seq, t_host=t, alpha=0.0,
                                       beta=0.0, d=0.0, ttl=0.1, mode=CommandMode.FORCE,
                                       force_target=float(set_point(t)), epoch=dev.epoch))
            dev._tick(t)
            st = dev.state(t)
            tr.t.append(t)
            tr.force.append(st.force)
            tr.true_force.append(hw.emulator.physics.force_n)
            tr.d.append(st.d)
            tr.mode.append(st.mode)
            tr.force_max.append(st.force_max)
            tr.force_target.append(st.force_target)
    finally:
        hw.close()
    return tr, dev


def settling_time(tr: Trace, target: float, t0: float, band: float) -> float:
    """First time after t0 from which the measured force stays within ±band of target [s]."""
    last_out = t0
    for t, f in zip(tr.t, tr.force, strict=True):
        if t >= t0 and abs(f - target) > band:
            last_out = t
    return last_out - t0


def smoothed(tr: Trace, window_s: float = 0.1) -> Trace:
    """The measured force as a moving mean over ``window_s`` (the FSR's read noise and the
    servos' 3 µs deadband steps are not what the finger feels as a response)."""
    if len(tr.t) < 2:
        return tr
    n = max(1, int(round(window_s / (tr.t[1] - tr.t[0]))))
    out = Trace(t=list(tr.t), true_force=list(tr.true_force), d=list(tr.d), mode=list(tr.mode),
                force_max=list(tr.force_max), force_target=list(tr.force_target))
    acc = 0.0
    for i, f in enumerate(tr.force):
        acc += f
        if i >= n:
            acc -= tr.force[i - n]
        out.force.append(acc / min(i + 1, n))
    return out
