"""`pi-thimble check`: validate the config, the calibration, the workspace's pulses, the links
and the hardware (or emulator); print a report (or JSON)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from typing import Any

from pi_thimble.cli.common import (
    Subcommands,
    add_config_arguments,
    can_problem,
    load_config,
    load_rig,
    serial_port_problem,
)
from pi_thimble.config import CanLinkConfig, Config, LinkConfig, SerialLinkConfig
from pi_thimble.errors import ConfigError, ThimbleError
from pi_thimble.hardware import Hardware, open_hardware
from pi_thimble.service_setup import load_calibration

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``check`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "check", help="validate the config and the hardware (or emulator), print a report",
        description="Validate the config, the calibration file and the workspace's pulses, "
        "open the hardware, read the ADC, write the safe pose, ask the servo chip; print a "
        "report. Exit 1 when something failed, 2 on a configuration error.")
    add_config_arguments(sp)
    sp.add_argument("--json", action="store_true", help="print the report as JSON")
    sp.set_defaults(func=run)
    return sp


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every part passed, 1 when one failed."""
    # --- one-Pi rig: a [[thimbles]] config checks every thimble (or --thimble) ---
    rig = load_rig(args)
    if rig.multi and args.thimble is None:
        results = [_check_one(c, args, show=not args.json) for c in rig.thimbles]
        if args.json:
            print(json.dumps([r for _, r in results], indent=2, default=str))
        ok_all = all(ok for ok, _ in results)
        if not args.json:
            print(f"{len(results)} thimbles: " + ("OK" if ok_all else "FAILED"))
        return 0 if ok_all else 1
    # --- end one-Pi rig ---
    ok, _ = _check_one(load_config(args), args)
    return 0 if ok else 1


def _check_one(cfg: Config, args: argparse.Namespace,
              show: bool = True) -> tuple[bool, dict[str, Any]]:
    """Check one thimble; print its report (``show``: as ``--json`` says) and, when it
    failed, one line on stderr naming what failed."""
    ok, report = _check(cfg)
    report["ok"] = ok
    if show and args.json:
        print(json.dumps(report, indent=2, default=str))
    elif show:
        _print_report(cfg, report, ok)
    if not ok:  # what failed, also on stderr (stdout may be a report or JSON)
        _print_failure(cfg, report)
    return ok, report


def _check(cfg: Config) -> tuple[bool, dict[str, Any]]:
    """(passed, report): calibration, workspace, links and hardware of one thimble."""
    report: dict[str, Any] = {"config": cfg.source, "device": dataclasses.asdict(cfg.device),
                              "backend": cfg.hardware.backend}
    report["calibration"] = _calibration_report(cfg)
    report.update(_workspace_report(cfg))
    # links: a serial port or CAN interface that is not there fails here, not at `run`
    report["links"] = [_link_report(lc) for lc in cfg.links]
    report["hardware"] = _hardware_report(cfg)
    ok = all("error" not in report[part] for part in ("calibration", "hardware")) and \
        all("error" not in lr for lr in report["links"])
    return ok, report


def _calibration_report(cfg: Config) -> dict[str, Any]:
    try:
        cal = load_calibration(cfg, quiet=True)
    except ConfigError as exc:
        return {"path": str(cfg.calibration_path), "error": str(exc)}
    return {"path": str(cfg.calibration_path), "present": cal is not None,
            "fitted": bool(cal and cal.is_fitted)}


def _workspace_report(cfg: Config) -> dict[str, Any]:
    """The corners of the workspace map to pulses inside the bounds; the geometry hash."""
    from pi_thimble import kinematics, limits  # numpy: deferred so that --help stays light

    lim, g = cfg.limits, cfg.geometry
    worst = []
    for a, b, d in ((0, 0, 0), (lim.tilt_max_rad, 0, lim.d_max_m), (0, lim.tilt_max_rad, 0),
                    (-lim.tilt_max_rad, 0, lim.d_max_m), (0, -lim.tilt_max_rad, lim.d_max_m)):
        ik = kinematics.inverse_kinematics(g, a, b, d)
        pr = limits.limit_pulses(ik.pulses_us.tolist(), lim.pulse_min_us, lim.pulse_max_us)
        worst.append({"pose": [a, b, d], "pulses_us": [round(p, 1) for p in ik.pulses_us],
                      "in_bounds": not pr.saturated and ik.in_range})
    report: dict[str, Any] = {"workspace": worst}
    if not all(w["in_bounds"] for w in worst):
        report["workspace_warning"] = ("some workspace corners need pulses outside "
                                       "[pulse_min_us, pulse_max_us]: they will be saturated")
    report["geometry_hash"] = f"{kinematics.geometry_hash(g):#010x}"
    return report


def _link_report(lc: LinkConfig) -> dict[str, Any]:
    if isinstance(lc, SerialLinkConfig):
        problem, what = serial_port_problem(lc.url), f"serial {lc.url}"
    elif isinstance(lc, CanLinkConfig):
        problem, what = can_problem(lc.interface, lc.channel), \
            f"can {lc.interface}/{lc.channel}"
    else:
        problem, what = None, f"zenoh listen {list(lc.listen)} connect {list(lc.connect)}"
    return {"link": what, **({"error": problem} if problem else {"ok": True})}


def _hardware_report(cfg: Config) -> dict[str, Any]:
    try:
        hw = open_hardware(cfg)
    except (ThimbleError, OSError) as exc:
        return {"error": str(exc)}
    try:
        return _exercise(cfg, hw)
    except (ThimbleError, OSError) as exc:
        return {"error": str(exc)}
    finally:
        hw.close()


def _exercise(cfg: Config, hw: Hardware) -> dict[str, Any]:
    """Read the ADC, write the safe pose, ask the servo chip."""
    from pi_thimble import kinematics, limits  # numpy: deferred so that --help stays light
    from pi_thimble.fsr import classify_reading

    lim = cfg.limits
    hwr: dict[str, Any] = {"describe": hw.describe()}
    volts: list[float] = []
    for _ in range(10):
        hw.read_volts(volts)
        time.sleep(0.002)
    v = sorted(volts)[len(volts) // 2]
    hwr["adc_median_v"] = round(v, 5)
    hwr["fsr_reading"] = classify_reading(v, cfg.fsr.v_supply, cfg.fsr.r_m_ohm).value
    safe = kinematics.inverse_kinematics(cfg.geometry, 0.0, 0.0, 0.0).pulses_us.tolist()
    pr = limits.limit_pulses(safe, lim.pulse_min_us, lim.pulse_max_us)
    hw.write_pulses(pr.pulses_us)
    hw.check()
    hwr["safe_pose_pulses_us"] = [round(p, 1) for p in pr.pulses_us]
    return hwr


def _print_report(cfg: Config, report: dict[str, Any], ok: bool) -> None:
    print(f"config     {report['config']}: valid")
    print(f"device     {cfg.device.id} ({cfg.device.name}), {cfg.rates.loop_hz:g} Hz, "
          f"watchdog {cfg.safety.watchdog_s * 1e3:g} ms, backend {cfg.hardware.backend}")
    cal = report.get("calibration", {})
    print(f"calibration {cal.get('path')}: " + (
        cal["error"] if "error" in cal else
        ("fitted" if cal.get("fitted") else "present, nominal") if cal.get("present")
        else "missing (nominal FSR curve; run `pi-thimble calibrate`)"))
    print(f"geometry   hash {report['geometry_hash']}")
    if "workspace_warning" in report:
        print(f"workspace  WARNING: {report['workspace_warning']}")
    for lr in report.get("links", []):
        print(f"link       {lr['link']}: " + (f"FAILED: {lr['error']}" if "error" in lr
                                              else "ok"))
    hw = report.get("hardware", {})
    if "error" in hw:
        print(f"hardware   FAILED: {hw['error']}")
    else:
        d = hw["describe"]
        print(f"adc        {d['adc']['chip']} channel {d['adc_channel']}: "
              f"{hw['adc_median_v']:.4f} V ({hw['fsr_reading']})")
        print(f"servos     {d['servos']['chip']}: safe pose "
              f"{hw['safe_pose_pulses_us']} µs written")
    print("OK" if ok else "FAILED")


def _print_failure(cfg: Config, report: dict[str, Any]) -> None:
    errs = [f"link {lr['link']}: {lr['error']}" for lr in report.get("links", [])
            if "error" in lr]
    for part in ("calibration", "hardware"):
        if "error" in report.get(part, {}):
            errs.append(f"{part}: {report[part]['error']}")
    print(f"pi-thimble check: FAILED ({cfg.device.name}): {'; '.join(errs)}",
          file=sys.stderr)
