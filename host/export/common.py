"""What every export shares: the recording read and checked, the output written whole or not
at all.

A missing file, a file that is not MCAP, a recording that is not whole (its writer died: no
summary and footer) and an output that exists without ``force`` are refused before anything
is written (:class:`pi_thimble.errors.ConfigError`: exit 2). The output is built in a hidden
folder beside it and renamed into place at the end; a failure removes that folder, so the
output path is untouched either way.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pi_thimble.errors import ConfigError

from host.recording.recorder import (
    MCAP_MAGIC,
    is_complete,
    read_metadata,
    read_recording,
    time_origin_ns,
)

__all__ = ["Recording", "open_recording", "staged_output", "check_output"]


@dataclass
class Recording:
    """One session recording, read whole: ``channels`` {topic: [(t [s], message)]}."""

    path: Path
    channels: dict[str, list[tuple[float, Any]]]
    time_origin_ns: int
    metadata: dict[str, dict[str, str]]

    def info(self) -> dict[str, Any]:
        msgs = self.channels.get("/session/info") or []
        return dict(msgs[0][1]) if msgs else {}

    def thimbles(self) -> list[str]:
        """The thimbles' names, in the session's order."""
        names = list(self.info().get("thimbles", {}) or {})
        if names:
            return names
        return sorted({c.split("/")[2] for c in self.channels
                       if c.startswith("/thimble/") and c.endswith("/state")})

    def n_robots(self) -> int:
        n = self.info().get("n_robots")
        if n:
            return int(n)
        st = self.channels.get("/robots/state") or []
        return len(st[0][1]["q"]) if st else 0

    def ns(self, t: float) -> int:
        """The log time of session time t [ns since the epoch]."""
        return self.time_origin_ns + int(round(t * 1e9))


def open_recording(path: Path) -> Recording:
    """Read ``path`` (ConfigError, naming the file and what is wrong, if it is not a whole
    recording of thimble-host)."""
    p = Path(path)
    what = "a whole MCAP recording of thimble-host"
    if not p.exists():
        raise ConfigError("RECORDING", str(p), f"{what} (no such file)")
    if p.is_dir():
        raise ConfigError("RECORDING", str(p), f"{what} (it is a folder)")
    with p.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ConfigError("RECORDING", str(p), f"{what} (this file is not MCAP)")
    whole, why = is_complete(p)
    if not whole:
        raise ConfigError("RECORDING", str(p), f"{what} (it is truncated: {why})")
    channels = read_recording(p)
    if not channels.get("/robots/state"):
        raise ConfigError("RECORDING", str(p), f"{what} (it has no /robots/state: not a "
                          "session recording)")
    return Recording(p, channels, time_origin_ns(p), read_metadata(p))


def check_output(out: Path, force: bool) -> Path:
    """``out`` as an absolute path that may be written (ConfigError when it exists and
    ``force`` is not given, or its folder does not exist)."""
    o = Path(out).expanduser().absolute()
    if (o.exists() or o.is_symlink()) and not force:
        raise ConfigError("OUT", str(o), "a path that does not exist yet (or --force to "
                          "replace it)")
    if not o.parent.is_dir():
        raise ConfigError("OUT", str(o), f"a path in an existing folder ({o.parent} does "
                          "not exist)")
    return o


@contextlib.contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """A path of ``out``'s name (not created) in a fresh hidden folder beside ``out``, to
    build it in; on success it replaces ``out`` (whatever was there), on failure the hidden
    folder is removed and ``out`` is left as it was. (The same name, because a bag's
    metadata names its files after its folder.)"""
    stage = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    tmp = stage / out.name
    try:
        yield tmp
        if out.is_dir() and not out.is_symlink():
            shutil.rmtree(out)
        elif out.exists() or out.is_symlink():
            out.unlink()
        tmp.rename(out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
