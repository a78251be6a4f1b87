"""Replay the operator channel of a recording (docs/recording.md) as an operator source.

Two ways to play:
- timed (speed > 0): the sample shown at time `now` is the last one recorded at or before
  rec_t0 + (now - t_start) * speed; there is no thread, `latest()` looks it up on the clock.
  `step(t)` does the same with a caller's time (e.g. simulated time). Playback starts at the
  first `latest()`/`step()` call (t_start), not at start().
- as fast as asked (speed=None): every `next_sample()` delivers the next recorded sample.

Replayed samples are re-stamped onto the player's clock (t and t_rx), so staleness checks
work as live; seq counts up across loops. With loop=False the last sample stays the latest
after the end (it goes stale, so the session freezes as with a lost tracker) and `.finished`
turns True. Timing uses the recording's log times (the session time stamps).
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

from host.operators.backends import OperatorContext, ReplaySpec
from host.operators.base import (
    OperatorConfigError,
    OperatorError,
    OperatorPayloadError,
    OperatorSample,
    OperatorSource,
    sample_from_dict,
)
from host.recording.recorder import read_recording

log = logging.getLogger(__name__)


def load_operator_samples(path: str | os.PathLike[str], channel: str = "/operator"
                          ) -> list[tuple[float, OperatorSample]]:
    """[(log time [s], sample), ...] of one channel of a recording; bad messages skipped."""

    rec = read_recording(path, [channel])
    out: list[tuple[float, OperatorSample]] = []
    bad = 0
    for t, msg in rec.get(channel, []):
        try:
            out.append((t, sample_from_dict(msg)))
        except OperatorPayloadError as exc:
            bad += 1
            log.debug("skipping a bad %s message at t=%.3f: %s", channel, t, exc)
    if bad:
        log.warning("%s: skipped %d undecodable %s messages", path, bad, channel)
    return out


class ReplayOperator(OperatorSource):
    """Plays recorded operator samples back (see the module docstring).

    source: a recording path, or a list of (t [s], OperatorSample) already loaded.
    speed: playback rate (1.0 = recorded timing), or None for "as fast as asked".
    loop: start again after the last sample; the gap between loops is one median period.
    """

    def __init__(self, source: str | os.PathLike[str] | Sequence[tuple[float, OperatorSample]],
                 *, speed: float | None = 1.0, loop: bool = False, channel: str = "/operator",
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise OperatorConfigError("speed", speed, "a positive number, or None (as fast "
                                      "as asked)")
        if isinstance(source, str | os.PathLike):
            self._name = str(source)
            records = load_operator_samples(source, channel)
        else:
            self._name = "<samples>"
            records = list(source)
        if not records:
            raise OperatorError(f"no operator samples on {channel!r} in {self._name}")
        records.sort(key=lambda r: r[0])
        self._times = [r[0] for r in records]
        self._samples = [r[1] for r in records]
        self._speed = speed
        self._loop = loop
        self._clock = clock
        n = len(self._times)
        periods = sorted(b - a for a, b in zip(self._times, self._times[1:], strict=False))
        self._period = periods[len(periods) // 2] if periods else 0.01
        self._span = (self._times[-1] - self._times[0]) + self._period  # one loop [s]
        self._n = n
        self._t_start: float | None = None
        self._delivered = -1  # global index (loop * n + i) of the last delivered sample
        self._finished = False

    def describe(self) -> str:
        sp = "as fast as asked" if self._speed is None else f"speed {self._speed:g}"
        return (f"replay of {self._name}: {self._n} samples, {self.duration:.2f} s, {sp}"
                f"{', looping' if self._loop else ''}")

    @property
    def duration(self) -> float:
        """Recorded duration [s] (first to last sample)."""
        return self._times[-1] - self._times[0]

    @property
    def finished(self) -> bool:
        """True once the last sample was delivered (never with loop=True)."""
        return self._finished

    def __len__(self) -> int:
        return self._n

    # -- delivery
    def _deliver(self, g: int, t_play: float) -> OperatorSample:
        loop_i, i = divmod(g, self._n)
        s = self._samples[i]
        out = replace(s, t=t_play, t_rx=t_play, seq=g)
        self._delivered = g
        if not self._loop and i == self._n - 1:
            self._finished = True
        self._publish(out)
        return out

    def _index_at(self, now: float) -> int:
        """Global index of the sample due at `now` (-1 before the first)."""
        assert self._t_start is not None and self._speed is not None
        rec = (now - self._t_start) * self._speed  # [s] into the recording
        loop_i = 0
        if self._loop:
            loop_i = int(rec // self._span) if rec >= 0 else 0
            rec -= loop_i * self._span
        i = bisect.bisect_right(self._times, self._times[0] + rec) - 1
        if i < 0:
            return -1 if loop_i == 0 else loop_i * self._n - 1
        return loop_i * self._n + min(i, self._n - 1)

    def _play_time(self, g: int) -> float:
        assert self._t_start is not None and self._speed is not None
        loop_i, i = divmod(g, self._n)
        return self._t_start + ((self._times[i] - self._times[0]) + loop_i * self._span) \
            / self._speed

    def step(self, t: float) -> OperatorSample | None:
        """Timed playback at the caller's time t [s] (the first call sets the start)."""
        if self._speed is None:
            raise OperatorError("step() needs timed playback; with speed=None use "
                                "next_sample()")
        if self._t_start is None:
            self._t_start = float(t)
        g = self._index_at(t)
        if g > self._delivered:
            self._deliver(g, self._play_time(g))
        return super().latest()

    def latest(self) -> OperatorSample | None:
        """Timed: the sample due now on the clock. As fast as asked: the last next_sample()."""
        if self._speed is not None and self._started:
            return self.step(self._clock())
        return super().latest()

    def next_sample(self) -> OperatorSample | None:
        """Deliver the next recorded sample (None after the end when not looping)."""
        g = self._delivered + 1
        if not self._loop and g >= self._n:
            return None
        now = self._clock()
        return self._deliver(g, now)


def open_replay(spec: ReplaySpec, ctx: OperatorContext) -> ReplayOperator:
    """The ``replay:PATH`` back end (host.operators.backends)."""
    return ReplayOperator(spec.path)
