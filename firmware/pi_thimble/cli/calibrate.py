"""`pi-thimble calibrate`: fit the FSR curve to known weights and write the calibration file
(never replacing one without ``--force``; pi_thimble.calibration_guard)."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

from pi_thimble.calibration_guard import backup_existing, check_output
from pi_thimble.cli.common import Subcommands, add_config_arguments, load_config, output_file
from pi_thimble.config import Config
from pi_thimble.errors import ConfigError
from pi_thimble.hardware import Hardware, open_hardware

if TYPE_CHECKING:
    from pi_thimble.calibration import CalibrationSession
    from pi_thimble.fsr import FsrCalibration

log = logging.getLogger(__name__)

G_STANDARD = 9.80665  # standard gravity [m/s²]: --unit N and g to kg


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``calibrate`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "calibrate", help="calibrate the FSR with known weights, write the calibration file",
        description="Guide an FSR calibration: for each known weight (lightest first) place it "
        "centred on the FSR and press Enter; the divider is sampled, F = a·G^n is fitted "
        "(log F against log conductance) and written atomically to calibration_path (or "
        "--output). With the emulator, --non-interactive places the weights itself.")
    add_config_arguments(sp)
    sp.add_argument("--weights", default="0.5,1,2,5",
                    help="known weights, comma separated (default 0.5,1,2,5)")
    sp.add_argument("--unit", choices=("N", "g", "kg"), default="N",
                    help="unit of --weights (default N: the force of each weight)")
    sp.add_argument("--samples", type=int, default=50, help="divider samples per weight")
    sp.add_argument("--serial", default="", help="unit serial stored with the calibration")
    sp.add_argument("--output", default=None, metavar="PATH",
                    help="write here instead of the config's calibration_path")
    sp.add_argument("--non-interactive", action="store_true",
                    help="no prompts (emulator only: it places the weights)")
    sp.add_argument("--force", action="store_true",  # calibrations never lost
                    help="replace an existing calibration (it is kept as "
                    "<file>.<UTC time>.bak); without it an existing file is refused before "
                    "the first weight")
    sp.set_defaults(func=run)
    return sp


def _parse_weights(text: str, unit: str) -> list[float]:
    """``--weights`` in ``unit`` (N, g or kg) → masses [kg]; ConfigError unless two or more
    positive numbers."""
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ConfigError("--weights", text, "comma-separated numbers, e.g. 0.5,1,2,5") from exc
    if len(vals) < 2 or any(not v > 0 for v in vals):
        raise ConfigError("--weights", text, "two or more positive numbers")
    scale = {"N": 1.0 / G_STANDARD, "g": 1e-3, "kg": 1.0}[unit]
    return [v * scale for v in vals]  # kg


def run(args: argparse.Namespace) -> int:
    """Every argument and the output checked first; then the weights; then the file."""
    from pi_thimble.calibration import CalibrationSession  # numpy: deferred (--help stays light)

    cfg = load_config(args)
    weights_kg = _parse_weights(args.weights, args.unit)
    if args.samples < 5:
        raise ConfigError("--samples", args.samples, "an integer >= 5")
    # checked before the weight procedure, not after it (nothing is written on a refusal)
    out = output_file("--output" if args.output else "calibration_path",
                      Path(args.output) if args.output else cfg.calibration_path)
    if args.non_interactive and cfg.hardware.backend != "emulated":
        raise ConfigError("--non-interactive", True,
                          "only with --hardware emulated (real weights need a person)")
    check_output(out, args.force)  # calibrations never lost: refused before the first weight
    session = CalibrationSession(weights_kg=weights_kg, unit_serial=args.serial,
                                 r_m_ohm=cfg.fsr.r_m_ohm, v_supply=cfg.fsr.v_supply,
                                 samples_per_step=args.samples)
    cal = _measure(cfg, args, session)
    if cal is None:
        return 1
    _report_and_save(session, cal, out)
    return 0


def _measure(cfg: Config, args: argparse.Namespace,
             session: CalibrationSession) -> FsrCalibration | None:
    """Each weight in turn, the platform at rest; the fit, or None when aborted or a step
    was refused under ``--non-interactive`` (nothing written)."""
    from pi_thimble import kinematics, limits  # numpy: deferred so that --help stays light
    from pi_thimble.fsr import CalibrationError

    hw = open_hardware(cfg)
    emu = hw.emulator  # None on a Pi
    try:
        lim = cfg.limits
        safe = kinematics.inverse_kinematics(cfg.geometry, 0.0, 0.0, 0.0).pulses_us.tolist()
        hw.write_pulses(limits.limit_pulses(safe, lim.pulse_min_us, lim.pulse_max_us).pulses_us)
        hw.release()  # the platform rests; the weight sits on the FSR
        print(f"FSR calibration of device {cfg.device.id} ({cfg.device.name}), "
              f"{len(session.weights_kg)} weights, {args.samples} samples each")
        while not session.done:
            print(session.prompt())
            if emu is not None:
                emu.physics.set_known_force(session.known_force_n)
            if not args.non_interactive and not _wait_for_enter():
                print("\naborted: nothing written")
                return None
            _sample_step(session, hw)
            try:
                s = session.end_step()
            except CalibrationError as exc:
                print(f"  step refused: {exc}")
                if args.non_interactive:
                    return None
                continue
            print(f"  {s.known_force_n:.3f} N -> {s.volts:.4f} V (spread {s.spread:.1%})")
        if emu is not None:
            emu.physics.set_known_force(None)
        return session.finish()
    finally:
        hw.close()


def _wait_for_enter() -> bool:
    """False when the person aborted (Ctrl-C or end of input)."""
    try:
        input("  press Enter when the weight rests on the FSR (Ctrl-C aborts) ")
    except (EOFError, KeyboardInterrupt):
        return False
    return True


def _sample_step(session: CalibrationSession, hw: Hardware) -> None:
    session.begin_step()
    volts: list[float] = []
    while not session.step_complete:
        volts.clear()
        hw.read_volts(volts)
        for v in volts:
            if not session.step_complete:
                session.add_reading(v)
        time.sleep(0.005)


def _report_and_save(session: CalibrationSession, cal: FsrCalibration, out: Path) -> None:
    from pi_thimble.fsr import save_calibration  # numpy: deferred so that --help stays light

    print(f"fit: F = {cal.a:.6g} * G^{cal.n:.4f}   (G in S), break {cal.break_force_n} N")
    for r in session.residuals(cal):
        print(f"  {r.known_force_n:7.3f} N  fit {r.fitted_force_n:7.3f} N  "
              f"error {r.rel_error:+.2%}")
    print(f"rms error {cal.rms_rel_error:.2%}, max {cal.max_rel_error:.2%}")
    backup = backup_existing(out)  # calibrations never lost
    if backup is not None:
        print(f"previous calibration kept as {backup}")
    save_calibration(cal, out)
    print(f"written to {out}")
