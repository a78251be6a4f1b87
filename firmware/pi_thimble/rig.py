"""A rig: every thimble one Pi serves, from one config file.

A config without ``[[thimbles]]`` is one thimble, exactly as before (:func:`pi_thimble.config.
load`). With ``[[thimbles]]`` the top level holds what the thimbles share — ``[rates]``,
``[[links]]`` (one Zenoh session serves them all), ``[hardware]`` (the chips: one ADC, one servo
board) — plus defaults for the per-thimble tables; each ``[[thimbles]]`` entry holds what is its
own:

- ``[thimbles.device]`` (``id`` required, ``name``), ``calibration_path``;
- ``[thimbles.safety]``, ``[thimbles.geometry]``, ``[thimbles.limits]``, ``[thimbles.fsr]``
  (merged key by key over the top-level tables of the same name);
- ``[thimbles.hardware]`` with only ``adc.channel`` and ``adc.oversample``, ``servos.channels``
  (PCA9685, Maestro) or ``servos.gpios`` (lgpio), and ``[thimbles.hardware.emulator]``
  (seed, faults and status files of that thimble's emulated physics).

Each entry becomes one ordinary :class:`pi_thimble.config.Config` (validated by the same
reader, so every field check and message is the single-thimble one, prefixed
``thimbles[<i>].``); then the rig is checked as a whole: ids distinct, names distinct,
calibration files distinct, no ADC channel or servo channel / GPIO used twice (every channel is
on the chip: the per-thimble reader checks the range), only Zenoh links.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pi_thimble import config as config_mod
from pi_thimble.config import Config, ZenohLinkConfig, parse_toml
from pi_thimble.errors import ConfigError

#: keys a ``[[thimbles]]`` entry may have
THIMBLE_KEYS = ("device", "safety", "geometry", "limits", "fsr", "calibration_path", "hardware")
#: keys of ``[thimbles.hardware]``, by sub-table
THIMBLE_HW_KEYS = {"adc": ("channel", "oversample"), "servos": ("channels", "gpios"),
                   "emulator": None}
#: top-level keys that belong to each thimble and so may not sit beside ``[[thimbles]]``
_PER_THIMBLE_ONLY = ("device", "calibration_path")
MAX_THIMBLES = 8  #: MCP3008: eight inputs; PCA9685: five three-servo groups (16 channels)


@dataclass(frozen=True)
class Rig:
    """The validated thimbles of one config file (one entry for a single-thimble config)."""

    thimbles: tuple[Config, ...]
    source: str
    multi: bool  #: the file has ``[[thimbles]]`` (even if only one)

    @property
    def shared(self) -> Config:
        """The first thimble's config: its rates, links and shared hardware are everyone's."""
        return self.thimbles[0]

    def select(self, which: str | int | None) -> Config:
        """One thimble by id or name (None: the only one; ConfigError if there are several)."""
        if which is None:
            if len(self.thimbles) == 1:
                return self.thimbles[0]
            names = ", ".join(f"{c.device.id} ({c.device.name})" for c in self.thimbles)
            raise ConfigError("--thimble", None, f"one of the config's thimbles: {names}")
        for c in self.thimbles:
            if str(c.device.id) == str(which) or c.device.name == str(which):
                return c
        names = ", ".join(f"{c.device.id} ({c.device.name})" for c in self.thimbles)
        raise ConfigError("--thimble", which, f"an id or name of: {names}")


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _check_entry(i: int, entry: Any) -> None:
    where = f"thimbles[{i}]"
    if not isinstance(entry, Mapping):
        raise ConfigError(where, entry, "a table ([[thimbles]])")
    for k in entry:
        if k not in THIMBLE_KEYS:
            raise ConfigError(f"{where}.{k}", entry[k],
                              f"known keys here: {', '.join(THIMBLE_KEYS)} (rates, links and "
                              f"the chips of [hardware] are shared: set them at the top level)")
    dev = entry.get("device")
    if not isinstance(dev, Mapping) or "id" not in dev:
        raise ConfigError(f"{where}.device.id", None, "an integer 0..65535 (each thimble its own)")
    hw = entry.get("hardware", {})
    if not isinstance(hw, Mapping):
        raise ConfigError(f"{where}.hardware", hw, "a table")
    for k, v in hw.items():
        if k not in THIMBLE_HW_KEYS:
            raise ConfigError(f"{where}.hardware.{k}", v,
                              f"known keys here: {', '.join(THIMBLE_HW_KEYS)} (backend and "
                              f"chips are shared: set them in the top-level [hardware])")
        allowed = THIMBLE_HW_KEYS[k]
        if allowed is None:
            continue
        if not isinstance(v, Mapping):
            raise ConfigError(f"{where}.hardware.{k}", v, "a table")
        for kk in v:
            if kk not in allowed:
                raise ConfigError(f"{where}.hardware.{k}.{kk}", v[kk],
                                  f"known keys here: {', '.join(allowed)} (the chip's other "
                                  f"fields are shared: set them in [hardware.{k}])")


def from_dict(data: Mapping[str, Any], *, base_dir: Path | None = None,
              source: str = "<dict>") -> Rig:
    """Validate a parsed document: one thimble, or a ``[[thimbles]]`` rig."""
    if "thimbles" not in data:
        return Rig((config_mod.from_dict(data, base_dir=base_dir, source=source),), source,
                   False)
    entries = data["thimbles"]
    if not isinstance(entries, list) or not entries:
        raise ConfigError("thimbles", entries, "a non-empty array of tables ([[thimbles]])")
    if len(entries) > MAX_THIMBLES:
        raise ConfigError("thimbles", f"{len(entries)} entries", f"at most {MAX_THIMBLES}")
    for k in _PER_THIMBLE_ONLY:
        if k in data:
            raise ConfigError(k, data[k], f"absent beside [[thimbles]]: each thimble has its own "
                              f"(thimbles[<i>].{k})")
    shared = {k: v for k, v in data.items() if k != "thimbles"}
    cfgs: list[Config] = []
    for i, entry in enumerate(entries):
        _check_entry(i, entry)
        merged = _merge(shared, entry)
        try:
            cfgs.append(config_mod.from_dict(merged, base_dir=base_dir, source=source))
        except ConfigError as exc:
            raise ConfigError(f"thimbles[{i}].{exc.field}", exc.value, exc.allowed) from exc
    _check_rig(cfgs)
    return Rig(tuple(cfgs), source, True)


def _check_rig(cfgs: list[Config]) -> None:
    """Cross-thimble rules (ids, names, files, channels, links)."""
    seen: dict[str, dict[Any, int]] = {"device.id": {}, "device.name": {},
                                       "calibration_path": {}, "hardware.adc.channel": {},
                                       "servo": {}, "truth_file": {}}
    drv = cfgs[0].hardware.servos.driver
    servo_field = "hardware.servos.gpios" if drv == "lgpio" else "hardware.servos.channels"

    def claim(kind: str, i: int, value: Any, field: str, shown: Any) -> None:
        table = seen[kind]
        if value in table:
            raise ConfigError(f"thimbles[{i}].{field}", shown,
                              f"a value not used by thimbles[{table[value]}] (each thimble needs "
                              f"its own)")
        table[value] = i

    for i, c in enumerate(cfgs):
        claim("device.id", i, c.device.id, "device.id", c.device.id)
        claim("device.name", i, c.device.name, "device.name", c.device.name)
        claim("calibration_path", i, str(c.calibration_path), "calibration_path",
              str(c.calibration_path))
        claim("hardware.adc.channel", i, c.hardware.adc.channel, "hardware.adc.channel",
              c.hardware.adc.channel)
        truth = config_mod.truth_path(c)
        if truth is not None:
            claim("truth_file", i, str(truth), "hardware.emulator.truth_file",
                  c.hardware.emulator.truth_file)
        chans = c.hardware.servos.gpios if drv == "lgpio" else c.hardware.servos.channels
        for ch in chans:
            claim("servo", i, ch, servo_field, list(chans))
        for j, lc in enumerate(c.links):
            if not isinstance(lc, ZenohLinkConfig) and len(cfgs) > 1:
                raise ConfigError(f"links[{j}].type", lc.kind,
                                  "'zenoh' with several [[thimbles]] (a serial or CAN link "
                                  "serves one thimble: run one service per such thimble)")


def loads(text: str, *, base_dir: Path | None = None, source: str = "<string>") -> Rig:
    return from_dict(parse_toml(text, source), base_dir=base_dir, source=source)


def load(path: str | os.PathLike[str] | None = None) -> Rig:
    """Load a config file (None: the shipped single-thimble defaults)."""
    if path is None:
        return Rig((config_mod.load(None),), f"pi_thimble/{config_mod.DEFAULT_CONFIG_NAME}",
                   False)
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except OSError as exc:
        raise ConfigError("--config", str(p), f"a readable TOML file ({exc.strerror})") from exc
    return loads(text, base_dir=p.resolve().parent, source=str(p))


def with_backend(rig: Rig, backend: str) -> Rig:
    """The same rig with ``hardware.backend`` replaced (``--hardware``)."""
    import dataclasses
    from typing import cast

    if backend not in ("pi", "emulated"):
        raise ConfigError("--hardware", backend, "'pi' or 'emulated'")
    be = cast(Literal["pi", "emulated"], backend)
    return dataclasses.replace(rig, thimbles=tuple(
        dataclasses.replace(c, hardware=dataclasses.replace(c.hardware, backend=be))
        for c in rig.thimbles))
