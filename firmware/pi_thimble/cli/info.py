"""`pi-thimble info`: versions, calibration, limits and geometry hash, from the local config or
asked of a running device over Zenoh (``--remote``)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import Any

from pi_thimble import __version__, zenoh_config
from pi_thimble.cli.common import Subcommands, add_config_arguments, load_config, positive
from pi_thimble.config import Config, ZenohLinkConfig
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import PROTOCOL_VERSION
from pi_thimble.service_setup import load_calibration

log = logging.getLogger(__name__)


def register(sub: Subcommands) -> argparse.ArgumentParser:
    """Add the ``info`` subcommand to the dispatcher's subparsers."""
    sp = sub.add_parser(
        "info", help="print versions, calibration, limits and geometry hash",
        description="Print firmware and protocol versions, the calibration, the limits and the "
        "geometry hash, from the local config (default) or, with --remote, asked of a running "
        "device over Zenoh (connects to the config's listen endpoint unless --connect).")
    add_config_arguments(sp, hardware=False)
    sp.add_argument("--remote", action="store_true", help="ask a running device over Zenoh")
    sp.add_argument("--timeout", type=float, default=5.0, help="remote answer timeout [s]")
    sp.add_argument("--json", action="store_true", help="print JSON")
    zenoh_config.add_zenoh_arguments(sp)
    sp.set_defaults(func=run)
    return sp


def _r(x: float) -> float:
    """A float as the wire's float32 carries it, without the float32 noise (7 digits)."""
    return float(f"{float(x):.7g}")


def _info_dict(device_id: int, name: str, firmware: str, protocol: int, cal: dict[str, Any],
              lim: object, geometry_hash: int, rate_hz: float, watchdog_s: float
              ) -> dict[str, Any]:
    """The one layout of `pi-thimble info`, local or --remote: the config's field names
    (units in the name), floats rounded to what the device carries. ``lim``: the config's
    limits, or anything with the same attribute names."""
    return {
        "device_id": device_id, "name": name,
        "firmware_version": firmware, "protocol_version": protocol,
        "calibration": {k: (_r(v) if isinstance(v, float) else v) for k, v in cal.items()},
        "limits": {k: _r(getattr(lim, a)) for k, a in (
            ("tilt_max_rad", "tilt_max_rad"), ("d_max_m", "d_max_m"),
            ("force_cap_n", "force_cap_n"), ("pulse_min_us", "pulse_min_us"),
            ("pulse_max_us", "pulse_max_us"))},
        "geometry_hash": f"{geometry_hash:#010x}",
        "rate_hz": _r(rate_hz), "watchdog_s": _r(watchdog_s),
    }


def _local_info(cfg: Config) -> dict[str, Any]:
    """What the config (and its calibration file) says."""
    from pi_thimble import kinematics  # numpy: deferred so that --help stays light
    from pi_thimble.fsr import FsrCalibration

    cal = load_calibration(cfg, quiet=True)
    c = cal or FsrCalibration(r_m_ohm=cfg.fsr.r_m_ohm, v_supply=cfg.fsr.v_supply)
    cal_d = {"a": c.a, "n": c.n, "break_force_n": c.break_force_n, "r_m_ohm": c.r_m_ohm,
             "v_supply": c.v_supply, "nominal": cal is None,
             "path": str(cfg.calibration_path)}
    return _info_dict(cfg.device.id, cfg.device.name, __version__, PROTOCOL_VERSION, cal_d,
                     cfg.limits, kinematics.geometry_hash(cfg.geometry), cfg.rates.loop_hz,
                     cfg.safety.watchdog_s)


def _zenoh_link(cfg: Config) -> ZenohLinkConfig:
    """The config's first Zenoh link (the defaults when it has none)."""
    return next((lc for lc in cfg.links if isinstance(lc, ZenohLinkConfig)), ZenohLinkConfig())


def _remote_info(cfg: Config, args: argparse.Namespace) -> dict[str, Any] | None:
    """What a running device answers over Zenoh within ``--timeout``; None: no answer."""
    zl = _zenoh_link(cfg)
    section = {"mode": "peer", "connect": list(zl.listen) if not args.connect else [],
               "listen": [], "multicast_scouting": False}
    zc = zenoh_config.config_from(args, section)
    with ZenohLink(zc, prefix=zl.prefix, role="host", device_id=cfg.device.id) as link:
        info = None
        deadline = time.monotonic() + args.timeout
        while info is None and time.monotonic() < deadline:
            info = link.request_info(timeout=min(1.0, args.timeout))
    if info is None:
        return None
    c, lim = info.calibration, info.limits
    cal_d = {"a": c.a, "n": c.n, "break_force_n": c.break_force, "r_m_ohm": c.r_m,
             "v_supply": c.v_supply}
    lim_ns = argparse.Namespace(tilt_max_rad=lim.tilt_max, d_max_m=lim.d_max,
                                force_cap_n=lim.force_cap, pulse_min_us=lim.pulse_min_us,
                                pulse_max_us=lim.pulse_max_us)
    return _info_dict(info.device_id, info.name, info.firmware_version, info.protocol_version,
                     cal_d, lim_ns, info.geometry_hash, info.rate_hz, info.watchdog_s)


def run(args: argparse.Namespace) -> int:
    """Print the info; exit 1 when ``--remote`` gets no answer."""
    positive("--timeout", args.timeout, unit="s")
    cfg = load_config(args)
    if args.remote:
        d = _remote_info(cfg, args)
        if d is None:
            where = ", ".join(args.connect or _zenoh_link(cfg).listen)
            print(f"pi-thimble info: no answer from device {cfg.device.id} at {where} within "
                  f"{args.timeout:g} s (is `pi-thimble run` running there? --connect "
                  "ENDPOINT names another)", file=sys.stderr)
            return 1
    else:
        d = _local_info(cfg)
    if args.json:
        print(json.dumps(d, indent=2, default=str))
    else:
        for k, v in d.items():
            if isinstance(v, dict):
                print(f"{k}:")
                for k2, v2 in v.items():
                    print(f"  {k2}: {v2}")
            else:
                print(f"{k}: {v}")
    return 0
