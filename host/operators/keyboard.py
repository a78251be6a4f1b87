"""An operator source driven from the keyboard, for a session without a motion-capture system.

Two fingertips (thumb, index) around a hand centre, placed like the scripted operator's
(:func:`host.operators.scripted.fingertips_from`): the centre starts at the scripted
operator's start position and the aperture (thumb-to-index distance) at its open spread.
Each key press moves the hand by ``step_m`` or the aperture by ``aperture_step_m``:

    w / s   +x / -x          a / d   +y / -y          r / f   up / down
    c / o   close / open the grip (aperture)           space   (nothing: a heartbeat)
    q       quit (the source reports ``done``; the session ends after its settle time);
            the end of the input does the same

Samples are published at ``rate_hz`` from a background thread whether or not a key was
pressed, so the session's operator watchdog stays quiet while the hand rests. Keys are read
from ``stream`` (default: standard input, switched to cbreak mode when it is a terminal, so a
key acts without Enter); any file-like object with ``read(1)`` works (tests feed a pipe).
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

import numpy as np

from host.operators.backends import KeyboardSpec, OperatorContext
from host.operators.base import (
    HandPose,
    OperatorConfigError,
    OperatorSample,
    OperatorSource,
)
from host.operators.scripted import ScriptedParams, finger_directions, fingertips_from

KEYS = {"w": (0, +1), "s": (0, -1), "a": (1, +1), "d": (1, -1), "r": (2, +1), "f": (2, -1)}
HELP = ("keyboard operator: w/s ±x, a/d ±y, r/f up/down, c/o close/open, q quit "
        "(keys act at once in a terminal)")


class KeyboardOperator(OperatorSource):
    """See the module docstring."""

    def __init__(self, *, stream: IO[str] | None = None, rate_hz: float = 100.0,
                 step_m: float = 0.005, aperture_step_m: float = 0.004,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        if not rate_hz > 0:
            raise OperatorConfigError("rate_hz", rate_hz, "> 0 Hz")
        p = ScriptedParams()
        self._centre = np.array(p.start_position, float)
        self._aperture = float(p.aperture_open)
        self._a_min, self._a_max = float(p.aperture_min), 0.2
        self._dirs = finger_directions(2, p.grasp_axis)
        self._names = ("thumb", "index")
        self._stream = stream
        self._rate = rate_hz
        self._step, self._a_step = step_m, aperture_step_m
        self._clock = clock
        self._stop = threading.Event()
        self._state_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._seq = 0
        self.done = False
        self.keys_read = 0
        self._restore: Any = None

    def describe(self) -> str:
        return f"keyboard ({'stdin' if self._stream is None else 'a stream'}), {self._rate:g} Hz"

    # -- keys
    def apply_key(self, ch: str) -> None:
        """Act on one key (also callable directly)."""
        with self._state_lock:
            self.keys_read += 1
            if ch in KEYS:
                axis, sign = KEYS[ch]
                self._centre[axis] += sign * self._step
            elif ch == "c":
                self._aperture = max(self._a_min, self._aperture - self._a_step)
            elif ch == "o":
                self._aperture = min(self._a_max, self._aperture + self._a_step)
            elif ch == "q":
                self.done = True

    def _read_keys(self) -> None:
        stream = self._stream if self._stream is not None else sys.stdin
        while not self._stop.is_set() and not self.done:
            try:
                ch = stream.read(1)
            except (OSError, ValueError):
                break
            if not ch:  # end of input: nothing more will come, as if q
                self.done = True
                break
            self.apply_key(ch.lower())

    # -- samples
    def sample(self) -> OperatorSample:
        with self._state_lock:
            centre, ap = self._centre.copy(), self._aperture
        now = self._clock()
        self._seq += 1
        tips = fingertips_from(centre, ap, self._dirs)
        return OperatorSample(t=now, fingertips=tips, fingertip_names=self._names,
                              valid_mask=np.ones(2, bool), seq=self._seq,
                              hand_pose=HandPose(centre, np.array([1.0, 0.0, 0.0, 0.0])),
                              t_rx=now, phase="keyboard")

    def _publish_loop(self) -> None:
        period = 1.0 / self._rate
        nxt = time.monotonic()
        while not self._stop.is_set():
            self._publish(self.sample())
            nxt += period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def _start(self) -> None:
        if self._stream is None and sys.stdin is not None and sys.stdin.isatty():
            with contextlib.suppress(Exception):
                import termios
                import tty

                fd = sys.stdin.fileno()
                old = termios.tcgetattr(fd)
                tty.setcbreak(fd)
                self._restore = (fd, old)
            print(HELP, file=sys.stderr, flush=True)
        for target, name in ((self._read_keys, "keyboard-keys"),
                             (self._publish_loop, "keyboard-samples")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def _close(self) -> None:
        self._stop.set()
        if self._restore is not None:
            import termios

            fd, old = self._restore
            with contextlib.suppress(Exception):
                termios.tcsetattr(fd, termios.TCSADRAIN, old)
        for th in self._threads:
            if th.name == "keyboard-samples":
                th.join(1.0)  # the key reader may sit in read(1): it is a daemon


def open_keyboard(spec: KeyboardSpec, ctx: OperatorContext) -> KeyboardOperator:
    """The ``keyboard`` back end (host.operators.backends): this terminal."""
    return KeyboardOperator()
