"""Builder's tools: `pi-thimble jog` (move the platform to a test pose) and `pi-thimble trim`
(find each servo's centre pulse and direction, save them to the config). docs/build.md.

Both open one thimble's hardware directly (the service must not run at the same time: stop it
first, ``systemctl stop pi-thimble``); on a shared PCA9685 they claim only that thimble's
three channels and leave a running chip alone. Every pose goes through the device's limits
(tilt, d, pulse bounds: :mod:`pi_thimble.limits`), every pulse through the pulse bounds;
what was limited is printed. At the end the platform goes back to the safe pose and the
servos are released.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pi_thimble import kinematics, limits
from pi_thimble import rig as rig_mod
from pi_thimble.atomic import atomic_write
from pi_thimble.calibration_guard import backup_existing
from pi_thimble.config import Config
from pi_thimble.errors import ConfigError
from pi_thimble.hardware import Hardware, open_hardware

TRIM_STEP_US = (1.0, 10.0, 50.0)  #: trim: fine, normal, coarse steps [µs]
DIRECTION_PROBE_US = 100.0  #: trim: the direction test moves this far from the centre [µs]


def _floats(text: str, n: int, field: str, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.replace(",", " ").split()]
    except ValueError as exc:
        raise ConfigError(field, text, what) from exc
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ConfigError(field, text, what)
    return vals


class Jogger:
    """One thimble's servos, moved through the limits."""

    def __init__(self, cfg: Config, hw: Hardware, say: Callable[[str], None] = print) -> None:
        self.cfg, self.hw, self.say = cfg, hw, say
        self.pulses: tuple[float, float, float] | None = None

    def pose(self, alpha: float, beta: float, d: float) -> tuple[float, float, float]:
        lim = self.cfg.limits
        clipped = limits.clip_pose(alpha, beta, d, lim)
        if clipped is None:
            raise ConfigError("pose", [alpha, beta, d], "finite numbers")
        a, b, dd, reasons = clipped
        if reasons:
            self.say(f"  limited to tilt ≤ {lim.tilt_max_rad:.3f} rad, d in [0, {lim.d_max_m}] m: "
                     f"({a:.4f}, {b:.4f}, {dd:.5f})")
        ik, in_range = kinematics.pulses_for_pose(self.cfg.geometry, a, b, dd)
        if not in_range:
            self.say("  WARNING: outside the servos' travel: pulses saturated")
        return self.raw_pulses(ik)

    def raw_pulses(self, pulses: Iterable[float]) -> tuple[float, float, float]:
        lim = self.cfg.limits
        pr = limits.limit_pulses(list(pulses), lim.pulse_min_us, lim.pulse_max_us)
        p = (pr.pulses_us[0], pr.pulses_us[1], pr.pulses_us[2])
        if pr.saturated:
            self.say(f"  pulses limited to [{lim.pulse_min_us:g}, {lim.pulse_max_us:g}] µs")
        self.hw.write_pulses(p)
        self.pulses = p
        self.say(f"  pulses {p[0]:.1f} {p[1]:.1f} {p[2]:.1f} µs")
        return p

    def safe(self) -> None:
        self.pose(0.0, 0.0, 0.0)


def _open(cfg: Config) -> Hardware:
    return open_hardware(cfg)


# ----------------------------------------------------------------------------- jog


def cmd_jog(cfg: Config, args: argparse.Namespace) -> int:
    """`pi-thimble jog`: --pose A,B,D or --pulses P1,P2,P3 (held --hold s), or --interactive."""
    given = sum(x is not None for x in (args.pose, args.pulses)) + bool(args.interactive)
    if given != 1:
        raise ConfigError("jog", None, "exactly one of --pose A,B,D, --pulses P1,P2,P3 or "
                          "--interactive")
    if not 0.0 <= args.hold <= 600.0:
        raise ConfigError("--hold", args.hold, "0..600 s")
    hw = _open(cfg)
    try:
        j = Jogger(cfg, hw)
        print(f"jog thimble {cfg.device.id} ({cfg.device.name}); hardware "
              f"{cfg.hardware.backend}")
        if args.pose is not None:
            a, b, d = _floats(args.pose, 3, "--pose", "three numbers alpha,beta,d [rad, rad, m]")
            j.pose(a, b, d)
            time.sleep(args.hold)
        elif args.pulses is not None:
            j.raw_pulses(_floats(args.pulses, 3, "--pulses", "three pulse widths [µs]"))
            time.sleep(args.hold)
        else:
            print("commands: 'pose A B D' [rad rad m], 'pulses P1 P2 P3' [µs], 'safe', 'quit'")
            for line in sys.stdin:
                words = line.split()
                if not words:
                    continue
                try:
                    if words[0] in ("q", "quit", "exit"):
                        break
                    if words[0] == "safe":
                        j.safe()
                    elif words[0] == "pose":
                        j.pose(*_floats(" ".join(words[1:]), 3, "pose", "A B D"))
                    elif words[0] == "pulses":
                        j.raw_pulses(_floats(" ".join(words[1:]), 3, "pulses", "P1 P2 P3"))
                    else:
                        print(f"  unknown command {words[0]!r}")
                except ConfigError as exc:
                    print(f"  refused: {exc}")
        print("back to the safe pose; servos released")
        j.safe()
    finally:
        hw.close()
    return 0


# ----------------------------------------------------------------------------- trim


class EmulatedObserver:
    """Stands in for the builder's eye on the emulator: the emulated horn's angle (is it at
    its mark?) and whether a pulse step pulls the wire in."""

    def __init__(self, hw: Hardware) -> None:
        assert hw.emulator is not None, "the emulated backend only"
        self.emu = hw.emulator

    def _settle(self) -> None:
        for _ in range(15):  # the emulated servos move at their speed limit (≈ 0.15 s)
            time.sleep(0.01)
            self.emu.advance(time.monotonic())

    def horn_offset(self, k: int) -> float:
        """How far the horn is past its mark, in pulse terms [µs] (> 0: a smaller pulse
        brings it back)."""
        self._settle()
        srv = self.emu.physics.servos[k]
        return srv.angle_rad / srv.rad_per_us

    def pulls_in(self, k: int) -> bool:
        self._settle()
        ph = self.emu.physics
        return ph.geometry.direction[k] * ph.servos[k].angle_rad > 0


def _trim_emulated(j: Jogger, obs: EmulatedObserver, k: int, start: float
                   ) -> tuple[float, int]:
    pulses = list(j.pulses or (start,) * 3)
    centre = start
    for step in sorted(TRIM_STEP_US, reverse=True):  # coarse to fine, as by hand
        best: tuple[float, float] | None = None  # (|offset|, centre)
        prev = 0.0
        for _ in range(100):
            pulses[k] = centre
            j.hw.write_pulses(tuple(pulses))
            off = obs.horn_offset(k)
            if best is None or abs(off) < best[0]:
                best = (abs(off), centre)
            if abs(off) < step / 2 or prev * off < 0:  # there, or stepped across the mark
                break
            prev = off
            centre -= math.copysign(step, off)
        assert best is not None
        centre = best[1]
    pulses[k] = centre + DIRECTION_PROBE_US
    j.hw.write_pulses(tuple(pulses))
    direction = 1 if obs.pulls_in(k) else -1
    pulses[k] = centre
    j.hw.write_pulses(tuple(pulses))
    return centre, direction


def _trim_interactive(j: Jogger, k: int, start: float) -> tuple[float, int] | None:
    pulses = list(j.pulses or (start,) * 3)
    centre = start
    print(f"servo {k}: move the horn to its mark (docs/build.md: the horn square to the "
          f"body). Keys: + / - ({TRIM_STEP_US[1]:g} µs), ++ / -- ({TRIM_STEP_US[2]:g} µs), "
          f"> / < ({TRIM_STEP_US[0]:g} µs), Enter: accept, q: abort")
    while True:
        pulses[k] = centre
        j.hw.write_pulses(tuple(pulses))
        try:
            key = input(f"  servo {k} at {centre:.0f} µs> ").strip()
        except EOFError:
            return None
        steps = {"+": 10.0, "-": -10.0, "++": 50.0, "--": -50.0, ">": 1.0, "<": -1.0}
        if key == "":
            break
        if key == "q":
            return None
        if key in steps:
            centre += steps[key]
            lim = j.cfg.limits
            centre = min(max(centre, lim.pulse_min_us), lim.pulse_max_us)
        else:
            print("  + - ++ -- > < Enter q")
    pulses[k] = centre + DIRECTION_PROBE_US
    j.hw.write_pulses(tuple(pulses))
    try:
        ans = input(f"  now {DIRECTION_PROBE_US:g} µs more: did the wire wind in (that corner "
                    f"of the platform rose)? [y/n] ").strip().lower()
    except EOFError:
        return None
    pulses[k] = centre
    j.hw.write_pulses(tuple(pulses))
    return centre, (1 if ans.startswith("y") else -1)


def cmd_trim(cfg: Config, args: argparse.Namespace, config_path: str | None) -> int:
    """`pi-thimble trim`: each servo's centre pulse and direction, saved to the config."""
    emulated = cfg.hardware.backend == "emulated"
    if args.non_interactive and not emulated:
        raise ConfigError("--non-interactive", True, "only with --hardware emulated (a real "
                          "horn needs an eye)")
    if not args.dry_run and config_path is None:
        raise ConfigError("--config", None, "the config file to save the trim to (or --dry-run)")
    g = cfg.geometry
    hw = _open(cfg)
    try:
        j = Jogger(cfg, hw, say=lambda s: None)
        j.raw_pulses(g.center_us)
        centres, dirs = list(g.center_us), list(g.direction)
        for k in range(3):
            r = (_trim_emulated(j, EmulatedObserver(hw), k, g.center_us[k])
                 if args.non_interactive else _trim_interactive(j, k, g.center_us[k]))
            if r is None:
                print("aborted: nothing saved")
                return 1
            centres[k], dirs[k] = r
            print(f"servo {k}: centre {centres[k]:.0f} µs, direction {dirs[k]:+d}")
        j.say = print
        j.safe()
    finally:
        hw.close()
    centres = [float(round(c)) for c in centres]
    if args.dry_run:
        print(f"center_us = {centres}\ndirection = {dirs}  (not saved: --dry-run)")
        return 0
    assert config_path is not None
    backup = save_trim(Path(config_path), cfg, centres, dirs)
    print(f"saved to {config_path}: geometry.center_us = {centres}, geometry.direction = "
          f"{dirs} (previous file kept as {backup})")
    return 0


# ----------------------------------------------------------------------------- config edit

_HEADER = re.compile(r"^\s*\[(\[)?\s*([A-Za-z0-9_.\-\s]+?)\s*\]?\]\s*(#.*)?$")


def _set_keys(lines: list[str], start: int, end: int, table_header: str,
              values: dict[str, str]) -> list[str]:
    """In lines[start:end] (one thimble's part, or the whole file) set ``values`` in the table
    ``table_header``, adding the table at ``end`` when missing."""
    t0 = None
    for i in range(start, end):
        m = _HEADER.match(lines[i])
        if m and not m.group(1) and m.group(2).replace(" ", "") == table_header:
            t0 = i
            break
    if t0 is None:
        block = [f"[{table_header}]\n"] + [f"{k} = {v}\n" for k, v in values.items()]
        if end > 0 and lines[end - 1].strip():
            block.insert(0, "\n")
        return lines[:end] + block + lines[end:]
    t1 = end
    for i in range(t0 + 1, end):
        if _HEADER.match(lines[i]):
            t1 = i
            break
    out = lines[:t0 + 1]
    done = set()
    for line in lines[t0 + 1:t1]:
        key = line.split("=", 1)[0].strip() if "=" in line else None
        if key in values:
            out.append(f"{key} = {values[key]}\n")
            done.add(key)
        else:
            out.append(line)
    tail = [f"{k} = {v}\n" for k, v in values.items() if k not in done]
    while len(out) > t0 + 1 and not out[-1].strip():  # keep new keys inside the table
        tail.append(out.pop())
    return out + tail + lines[t1:]


def save_trim(path: Path, cfg: Config, centres: list[float], dirs: list[int]) -> Path:
    """Write ``geometry.center_us`` / ``direction`` of this thimble into the config file
    (its ``[thimbles.geometry]`` in a rig), after checking that the result loads; the previous
    file is kept as ``<name>.<UTC time>.bak``. Returns the backup's path."""
    text = path.read_text("utf-8")
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    values = {"center_us": "[" + ", ".join(f"{c:.1f}" for c in centres) + "]",
              "direction": "[" + ", ".join(str(d) for d in dirs) + "]"}
    rig = rig_mod.loads(text, base_dir=path.resolve().parent, source=str(path))
    if rig.multi:
        idx = next(i for i, c in enumerate(rig.thimbles) if c.device.id == cfg.device.id)
        starts = [i for i, line in enumerate(lines)
                  if (m := _HEADER.match(line)) and m.group(1)
                  and m.group(2).replace(" ", "") == "thimbles"]
        s0 = starts[idx]
        s1 = starts[idx + 1] if idx + 1 < len(starts) else len(lines)
        for i in range(s0 + 1, s1):  # a following top-level table ends this thimble too
            m = _HEADER.match(lines[i])
            if m and not m.group(2).replace(" ", "").startswith("thimbles"):
                s1 = i
                break
        new = _set_keys(lines, s0, s1, "thimbles.geometry", values)
    else:
        new = _set_keys(lines, 0, len(lines), "geometry", values)
    new_text = "".join(new)
    check = rig_mod.loads(new_text, base_dir=path.resolve().parent, source=str(path))
    got = check.select(cfg.device.id if check.multi else None).geometry
    if list(got.center_us) != centres or list(got.direction) != dirs:
        raise ConfigError(str(path), "trim", "a config the trim can be written into "
                          "(center_us / direction set elsewhere?)")
    backup = backup_existing(path)
    atomic_write(path, new_text.encode("utf-8"))
    assert backup is not None
    return backup


def geometry_with(cfg: Config, **kw: Any) -> Config:
    return dataclasses.replace(cfg, geometry=dataclasses.replace(cfg.geometry, **kw))
