"""The emulated thimble's ground truth: what the emulated finger really feels, per State.

For tests and reports only (docs/device.md, "Ground truth of the emulated finger"): the
device loop, the host and the links never read it. One CSV file per thimble, written by the
emulator (:class:`TruthWriter`, from :class:`pi_thimble.emulator.device.EmulatedThimble`) as
the device publishes each State, keyed by the State's ``seq`` and ``t_device`` so a report
joins it exactly with the recorded States. The first line is a comment: the schema and the
emulated part (``key=value`` pairs: the finger, the FSR part and its creep, the seed); then a
header row and one row per State:

=============  ====  ==================================================================
column         unit  what
=============  ====  ==================================================================
seq            –     the State's sequence number
t_device       s     the State's device time
t_emulator     s     the physics' own clock at its last step (the period's FSR read)
force_n        N     the force on the finger pad (normal force at the platform centre)
fsr_force_n    N     what the FSR's conductance stands for on the part's own loading
                     branch, noise-free: the reading of a perfect calibration
d_m            m     the platform's displacement (the real pose, not the command)
indent_m       m     the pad's indentation d + x_f − gap ("" without a finger)
contact        –     1 while the platform touches the pad, else 0
=============  ====  ==================================================================

:func:`read_truth` (a file) and :func:`parse_truth` (its text) read it back, pure.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)

SCHEMA = "pi_thimble.truth/1"
COLUMNS = ("seq", "t_device", "t_emulator", "force_n", "fsr_force_n", "d_m", "indent_m",
           "contact")


class TruthFormatError(ValueError):
    """A truth file that does not follow the format (names the line and what is wrong)."""


@dataclass(frozen=True)
class TruthRow:
    """The emulated finger at one State."""

    seq: int  #: the State's sequence number
    t_device: float  #: the State's device time [s]
    t_emulator: float  #: the physics' clock at its last step [s]
    force_n: float  #: the force on the finger pad [N]
    fsr_force_n: float  #: the FSR's reading on its own loading branch, noise-free [N]
    d_m: float  #: the platform's real displacement [m]
    indent_m: float  #: the pad's indentation [m] (NaN without a finger)
    contact: bool  #: the platform touches the pad


@dataclass(frozen=True)
class Truth:
    """A truth file: its header (``meta``: the schema's ``key=value`` pairs) and its rows."""

    meta: Mapping[str, str]
    rows: tuple[TruthRow, ...]

    @property
    def device_id(self) -> int:
        return int(self.meta["device_id"])

    def by_seq(self) -> dict[int, TruthRow]:
        """The rows by State seq (a seq repeated after a wrap of the u32: the later row)."""
        return {r.seq: r for r in self.rows}


def _fmt(v: float) -> str:
    return "" if math.isnan(v) else f"{v:.7g}"


def format_row(row: TruthRow) -> str:
    """One CSV line (with its newline)."""
    return (f"{row.seq},{row.t_device:.6f},{row.t_emulator:.6f},{_fmt(row.force_n)},"
            f"{_fmt(row.fsr_force_n)},{_fmt(row.d_m)},{_fmt(row.indent_m)},"
            f"{int(row.contact)}\n")


def format_header(meta: Mapping[str, object]) -> str:
    """The comment line and the column row."""
    pairs = " ".join(f"{k}={v}" for k, v in meta.items())
    return f"# {SCHEMA} {pairs}\n{','.join(COLUMNS)}\n"


def _float(text: str, lineno: int, col: str) -> float:
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise TruthFormatError(f"line {lineno}: {col} = {text!r} is not a number") from None


def parse_truth(text: str) -> Truth:
    """A truth file's text → :class:`Truth`. A last line cut short (a file still being written)
    is skipped; anything else that does not fit raises :class:`TruthFormatError`."""
    lines = text.split("\n")
    if not lines or not lines[0].startswith(f"# {SCHEMA}"):
        raise TruthFormatError(f"line 1: not a truth file (want '# {SCHEMA} ...')")
    meta: dict[str, str] = {}
    for pair in lines[0][len(f"# {SCHEMA}"):].split():
        k, sep, v = pair.partition("=")
        if not sep:
            raise TruthFormatError(f"line 1: {pair!r} is not key=value")
        meta[k] = v
    if len(lines) < 2 or lines[1].split(",") != list(COLUMNS):
        raise TruthFormatError(f"line 2: the columns must be {','.join(COLUMNS)}")
    rows: list[TruthRow] = []
    body = lines[2:]
    if not text.endswith("\n"):
        body = body[:-1]  # a last line cut short: the file is being written
    for i, line in enumerate(body):
        lineno = i + 3
        if line == "":
            continue
        parts = line.split(",")
        if len(parts) != len(COLUMNS):
            raise TruthFormatError(f"line {lineno}: {len(parts)} fields, want {len(COLUMNS)}")
        try:
            seq = int(parts[0])
            contact = int(parts[7])
        except ValueError:
            raise TruthFormatError(f"line {lineno}: seq and contact must be integers") from None
        rows.append(TruthRow(seq, _float(parts[1], lineno, "t_device"),
                             _float(parts[2], lineno, "t_emulator"),
                             _float(parts[3], lineno, "force_n"),
                             _float(parts[4], lineno, "fsr_force_n"),
                             _float(parts[5], lineno, "d_m"),
                             _float(parts[6], lineno, "indent_m"), bool(contact)))
    return Truth(meta, tuple(rows))


def read_truth(path: str | os.PathLike[str]) -> Truth:
    """Read a truth file (:func:`parse_truth`); OSError if it cannot be read."""
    return parse_truth(Path(path).read_text("utf-8"))


class TruthWriter:
    """Appends the rows of one thimble's truth file; the file is created (replacing an older
    run's) at the first row, flushed by :meth:`flush` and closed by :meth:`close`. A file that
    cannot be written is logged once and given up: the device loop is never disturbed."""

    def __init__(self, path: Path, meta: Mapping[str, object]) -> None:
        self.path = path
        self.meta = dict(meta)
        self.rows = 0
        self._f: IO[str] | None = None
        self._failed = False

    def write(self, row: TruthRow) -> None:
        if self._failed:
            return
        try:
            if self._f is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - closed in close
                self._f.write(format_header(self.meta))
                log.info("emulator ground truth: %s", self.path)
            self._f.write(format_row(row))
            self.rows += 1
        except OSError as exc:
            self._failed = True
            log.warning("truth file %s: %s (no more ground truth this run)", self.path, exc)

    def flush(self) -> None:
        if self._f is not None and not self._failed:
            try:
                self._f.flush()
            except OSError as exc:
                self._failed = True
                log.warning("truth file %s: %s (no more ground truth this run)", self.path, exc)

    def close(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError as exc:
                log.warning("truth file %s: %s", self.path, exc)


__all__ = ["COLUMNS", "SCHEMA", "Truth", "TruthFormatError", "TruthRow", "TruthWriter",
           "format_header", "format_row", "parse_truth", "read_truth"]
