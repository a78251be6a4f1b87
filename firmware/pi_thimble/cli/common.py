"""What the subcommands of ``pi-thimble`` share, and what both command-line tools
(``pi-thimble`` and ``thimble-host``) share: the exit-code rule, the one place an exception
becomes a one-line message, ``-v`` after the subcommand, and the checks of path arguments made
before any work (docs/cli.md).

Exit codes: 0 the command did what it said; 1 a failure at run time (a device that does not
answer, a file that cannot be read, a goal missed under ``--check``); 2 a usage or
configuration error (a bad flag value or config field), refused before anything changed;
130 interrupted by Ctrl-C before the command finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeAlias

from pi_thimble import rig as rig_mod
from pi_thimble.config import Config
from pi_thimble.errors import ConfigError, ThimbleError
from pi_thimble.rig import Rig

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

log = logging.getLogger(__name__)

#: What ``add_subparsers`` returns: each subcommand module's ``register`` takes it (argparse
#: has no public name for this type).
Subcommands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


# ----------------------------------------------------------------------------- pi-thimble's


def add_config_arguments(sp: argparse.ArgumentParser, hardware: bool = True) -> None:
    """The flags every ``pi-thimble`` subcommand takes: ``--config``, ``--hardware`` (unless
    ``hardware`` is False) and ``--thimble``."""
    sp.add_argument("--config", metavar="PATH", default=None,
                    help="device config TOML (default: the shipped pi_thimble/default.toml)")
    if hardware:
        sp.add_argument("--hardware", choices=("pi", "emulated"), default=None,
                        help="override hardware.backend: the real buses or the emulator")
    # --- one-Pi rig ---
    sp.add_argument("--thimble", metavar="ID|NAME", default=None,
                    help="with a [[thimbles]] config: this thimble only (run: serve only "
                    "it; default: all)")
    # --- end one-Pi rig ---


def load_config(args: argparse.Namespace) -> Config:
    """The config of one thimble: ``--config`` (a ``[[thimbles]]`` config: the one
    ``--thimble`` names, id or name), with ``--hardware`` applied."""
    cfg = rig_mod.load(args.config).select(getattr(args, "thimble", None))
    hw = getattr(args, "hardware", None)
    if hw is not None:
        cfg = dataclasses.replace(cfg, hardware=dataclasses.replace(cfg.hardware, backend=hw))
    return cfg


def load_rig(args: argparse.Namespace) -> Rig:
    """The whole config (one-Pi rig), with ``--hardware`` applied to every thimble."""
    rig = rig_mod.load(args.config)
    hw = getattr(args, "hardware", None)
    return rig_mod.with_backend(rig, hw) if hw is not None else rig


def add_verbose_everywhere(parser: argparse.ArgumentParser) -> None:
    """Let ``-v/--verbose`` be given after the subcommand as well as before it (every nested
    subparser gets it; a count given after the subcommand replaces the one before)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                if not any("-v" in a.option_strings for a in sp._actions):
                    sp.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                                    help="more logging (-vv for debug)")
                add_verbose_everywhere(sp)


def run_command(prog: str, func: Callable[[], Any], *, verbose: int = 0,
                usage_errors: tuple[type[BaseException], ...] = (),
                failures: tuple[type[BaseException], ...] = ()) -> int:
    """Run ``func`` and map what it raises to one line on stderr and the exit-code rule.

    ``usage_errors`` (and :class:`ConfigError`) exit 2; ``failures`` (and any other
    :class:`ThimbleError`, :class:`OSError`, and Zenoh's ``ZError``) exit 1; anything else is
    a bug: one line naming it, the traceback with ``-vv``, exit 1 (never a traceback without
    ``-vv``).
    """
    usage: tuple[type[BaseException], ...] = (ConfigError, *usage_errors)
    failed: tuple[type[BaseException], ...] = (ThimbleError, OSError, *failures)
    try:
        return int(func() or 0)
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except usage as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except failed as exc:
        print(f"{prog}: {_describe(exc)}", file=sys.stderr)
        if verbose >= 2:
            traceback.print_exc()
        return EXIT_FAILURE
    except Exception as exc:  # noqa: BLE001 - the process boundary
        if type(exc).__name__ == "ZError":  # zenoh's: a session or endpoint failed (run time)
            print(f"{prog}: Zenoh: {exc}", file=sys.stderr)
            if verbose >= 2:
                traceback.print_exc()
            return EXIT_FAILURE
        # a bug: one line, the traceback on request
        print(f"{prog}: unexpected error {type(exc).__name__}: {exc} (this is a bug; "
              "run again with -vv for the traceback)", file=sys.stderr)
        if verbose >= 2:
            traceback.print_exc()
        return EXIT_FAILURE


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.strerror or exc}: {exc.filename}"
    return str(exc) or type(exc).__name__


# ----------------------------------------------------------------------------- path checks


def _nearest_existing(p: Path) -> Path:
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _probe_writable(flag: str, value: Any, folder: Path) -> None:
    """Create and remove a temporary file in ``folder`` (nothing stays)."""
    if not folder.is_dir():
        raise ConfigError(flag, str(value), f"a path under a folder ({folder} is a file)")
    try:
        fd, name = tempfile.mkstemp(prefix=".probe-", dir=folder)
    except OSError as exc:
        raise ConfigError(flag, str(value), f"a path where this user can write ({folder}: "
                          f"{exc.strerror or exc})") from exc
    os.close(fd)
    os.unlink(name)


def output_dir(flag: str, value: str | os.PathLike[str]) -> Path:
    """An output folder given on the command line, as an absolute path (resolved once, here);
    ConfigError (exit 2) if it is a file or cannot be created. Creates nothing."""
    p = Path(value).expanduser().absolute()
    if p.exists() and not p.is_dir():
        raise ConfigError(flag, str(value), "a folder (it is a file)")
    _probe_writable(flag, value, _nearest_existing(p))
    return p


def output_file(flag: str, value: str | os.PathLike[str]) -> Path:
    """An output file given on the command line, as an absolute path; ConfigError (exit 2) if
    it is a folder or its folder cannot be created or written. Creates nothing."""
    p = Path(value).expanduser().absolute()
    if p.is_dir():
        raise ConfigError(flag, str(value), "a file path (it is a folder)")
    _probe_writable(flag, value, _nearest_existing(p.parent))
    return p


def input_file(flag: str, value: str | os.PathLike[str], what: str = "a file") -> Path:
    """An input file given on the command line; ConfigError (exit 2) if it is missing, a folder
    or unreadable."""
    p = Path(value).expanduser()
    if not p.exists():
        raise ConfigError(flag, str(value), f"{what} that exists (no such file)")
    if p.is_dir():
        raise ConfigError(flag, str(value), f"{what} (it is a folder)")
    if not os.access(p, os.R_OK):
        raise ConfigError(flag, str(value), f"{what} this user can read")
    return p


def positive(flag: str, value: float | int | None, *, allow_zero: bool = False,
             unit: str = "") -> None:
    """ConfigError (exit 2) unless ``value`` is a finite number > 0 (>= 0 with allow_zero)."""
    if value is None:
        return
    ok = value >= 0 if allow_zero else value > 0
    if not (ok and value == value and value != float("inf")):
        raise ConfigError(flag, value, f"a finite number {'>=' if allow_zero else '>'} 0"
                          + (f" {unit}" if unit else ""))


# ----------------------------------------------------------------------------- link checks


def serial_port_problem(url: str) -> str | None:
    """Why a serial link URL cannot work on this machine, or None (pyserial URLs such as
    loop:// or socket:// are not checked here)."""
    port = url
    for pre in ("serial://", "serial:"):
        if port.startswith(pre):
            port = port[len(pre):]
            break
    if not port:
        return "no port given (e.g. serial:///dev/ttyUSB0)"
    if port.startswith("/") and not Path(port).exists():
        return f"serial port {port} does not exist (`ls /dev/tty*` lists them; a USB adapter " \
               "appears as /dev/ttyUSB0 or /dev/ttyACM0 when plugged in)"
    return None


def can_problem(interface: str, channel: str) -> str | None:
    """Why a CAN link cannot work on this machine, or None (only socketcan is checked)."""
    if interface != "socketcan":
        return None
    if not channel:
        return "no CAN interface given (e.g. can://socketcan/can0)"
    if not (Path("/sys/class/net") / channel).exists():
        return (f"CAN interface {channel} does not exist on this machine (`ip link` lists "
                "them; bring one up with `ip link set can0 up type can bitrate 1000000`, or "
                "use can://virtual/<channel> for a test without hardware)")
    return None


# ----------------------------------------------------------------------------- progress


class ProgressTicker:
    """A context manager that writes ``label: 12 / 60 s`` to stderr every ``every`` seconds
    of wall time from its own thread (one updating line on a terminal, a line per tick
    otherwise), for commands that are busy for a known time (the benchmarks)."""

    def __init__(self, label: str, total_s: float, *, enabled: bool = True,
                 every: float = 2.0) -> None:
        self.label, self.total_s, self.every = label, total_s, every
        self.enabled = enabled and sys.stderr is not None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
        self._tty = self.enabled and sys.stderr.isatty()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(self.every):
            el = time.monotonic() - t0
            line = f"{self.label}: {el:5.0f} / {self.total_s:g} s"
            sys.stderr.write(("\r" + line + "\x1b[K") if self._tty else line + "\n")
            sys.stderr.flush()

    def __enter__(self) -> ProgressTicker:
        if self.enabled:
            sys.stderr.write(f"{self.label}: running for about {self.total_s:g} s\n")
            sys.stderr.flush()
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self._stop.set()
            self._thread.join(1.0)
            if self._tty:
                sys.stderr.write("\n")
                sys.stderr.flush()
