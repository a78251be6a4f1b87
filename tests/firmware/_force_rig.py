"""The device service over the emulated thimble on a simulated clock: the force loop's rig."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from pi_thimble import config
from pi_thimble.calibration import CalibrationSession
from pi_thimble.device import DeviceService
from pi_thimble.emulator.truth import Truth, read_truth
from pi_thimble.fsr import FsrCalibration
from pi_thimble.hardware import Hardware, open_hardware
from pi_thimble.protocol import Command, CommandMode, Mode, ModeReason


@dataclass
class Trace:
    t: list[float] = field(default_factory=list)
    seq: list[int] = field(default_factory=list)  # the State's seq (joins the truth file)
    force: list[float] = field(default_factory=list)  # the State's (what the device regulates)
    true_force: list[float] = field(default_factory=list)  # the emulated pad's
    d: list[float] = field(default_factory=list)
    mode: list[Mode] = field(default_factory=list)
    reason: list[ModeReason] = field(default_factory=list)
    force_max: list[float] = field(default_factory=list)
    force_target: list[float] = field(default_factory=list)


def rig_config(*, d_max_m: float = 0.010, seed: int = 0, truth_file: str = "",
               **emu: float) -> config.Config:
    c = config.load()
    hw = dataclasses.replace(c.hardware, backend="emulated",
                             emulator=dataclasses.replace(c.hardware.emulator, seed=seed,
                                                          truth_file=truth_file, **emu))
    lim = dataclasses.replace(c.limits, d_max_m=d_max_m)
    return dataclasses.replace(c, hardware=hw, limits=lim)


def calibrate(hw: Hardware) -> FsrCalibration:
    """`pi-thimble calibrate --non-interactive` on the emulated FSR: the default known weights,
    lightest first, read through the ADC driver (the loading branch, as a lab does)."""
    ph = hw.emulator.physics
    session = CalibrationSession(samples_per_step=50)
    volts: list[float] = []
    while not session.done:
        ph.set_known_force(session.known_force_n)
        session.begin_step()
        while not session.step_complete:
            volts.clear()
            hw.read_volts(volts)
            for v in volts:
                if not session.step_complete:
                    session.add_reading(v)
        session.end_step()
    ph.set_known_force(None)
    return session.finish(fitted_at="rig")


def run_force(cfg: config.Config, set_point, duration_s: float, *,
              during=None, send=None, calibrated: bool = False) -> tuple[Trace, DeviceService]:
    """FORCE commands every period with ``set_point(t)`` [N] for ``duration_s`` [s] of
    simulated time; ``during(t, device, emulator)`` is called each period (faults, fingers).
    ``calibrated``: the FSR is calibrated first (as the host's emulated services are), else
    the device runs on the nominal FSR 400 curve."""
    now = [0.0]
    hw = open_hardware(cfg, clock=lambda: now[0])
    try:
        cal = calibrate(hw) if calibrated else None
        dev = DeviceService(cfg, hw, cal, clock=lambda: now[0])
        period = dev.period
        tr = Trace()
        seq = 0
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
            st = dev.state(t)  # the State this period publishes (seq, before the tick)
            dev._tick(t)
            tr.t.append(t)
            tr.seq.append(st.seq)
            st = dev.state(t)
            tr.force.append(st.force)
            tr.true_force.append(hw.emulator.physics.force_n)
            tr.d.append(st.d)
            tr.mode.append(st.mode)
            tr.reason.append(st.reason)
            tr.force_max.append(st.force_max)
            tr.force_target.append(st.force_target)
    finally:
        hw.close()
    return tr, dev


def truth_error(tr: Trace, truth: Truth, asked: float, t0: float) -> tuple[float, float]:
    """(rms, mean) of true force / asked − 1 over the States from ``t0`` [s], the true force
    taken from the truth file's row of each State (joined by seq) [-]."""
    rows = truth.by_seq()
    errs = [rows[s].force_n / asked - 1.0 for t, s in zip(tr.t, tr.seq, strict=True)
            if t >= t0]
    return math.sqrt(sum(e * e for e in errs) / len(errs)), sum(errs) / len(errs)


def hold_truth(tmp: Path, stiffness: float, *, seed: int = 0, hold_s: float = 120.0,
               asked: float = 2.0, t_on: float = 0.5, **emu: float
               ) -> tuple[Trace, Truth, DeviceService]:
    """A FORCE hold of ``asked`` [N] from ``t_on`` to ``hold_s`` [s] on a calibrated emulated
    thimble whose finger has ``stiffness`` [N/m] (the rest drawn from ``seed``); returns the
    trace, the emulator's truth file read back and the device."""
    path = tmp / f"hold-{stiffness:g}-{seed}.truth.csv"
    cfg = rig_config(seed=seed, truth_file=str(path), finger_stiffness_n_m=stiffness, **emu)
    tr, dev = run_force(cfg, lambda t: asked if t >= t_on else 0.0, hold_s, calibrated=True)
    return tr, read_truth(path), dev


def settling_time(tr: Trace, target: float, t0: float, band: float) -> float:
    """First time after t0 from which the measured force stays within ±band of target [s]."""
    last_out = t0
    for t, f in zip(tr.t, tr.force, strict=True):
        if t >= t0 and abs(f - target) > band:
            last_out = t
    return last_out - t0


def smoothed(tr: Trace, window_s: float = 0.1) -> Trace:
    """The measured force as a moving mean over ``window_s`` (the FSR's read noise and the
    platform's one-count servo steps are not what the finger feels as a response)."""
    if len(tr.t) < 2:
        return tr
    n = max(1, int(round(window_s / (tr.t[1] - tr.t[0]))))
    out = Trace(t=list(tr.t), seq=list(tr.seq), true_force=list(tr.true_force), d=list(tr.d),
                mode=list(tr.mode), reason=list(tr.reason), force_max=list(tr.force_max),
                force_target=list(tr.force_target))
    acc = 0.0
    for i, f in enumerate(tr.force):
        acc += f
        if i >= n:
            acc -= tr.force[i - n]
        out.force.append(acc / min(i + 1, n))
    return out
