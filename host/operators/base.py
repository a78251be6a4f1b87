"""The one operator-input interface: a sample of tracked fingertips, and a source of them.

Every operator source (scripted, file replay, Qualisys QTM, Zenoh topic) delivers
`OperatorSample`s: the M fingertip positions x_i^h of Sec. III.A [m, world frame], which the
forward mapping (26)-(30) turns into a virtual object and its motion. A source keeps the latest
sample only (never a queue); the session asks for it at its own rate and freezes the object
reference when the sample is stale or untracked (docs/device.md, docs/session.md): see `is_stale`
and `should_freeze`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from host.errors import BridgeError

log = logging.getLogger(__name__)

DEFAULT_FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")


class OperatorError(BridgeError):
    """Root of every error host.operators raises on purpose."""


class OperatorConfigError(OperatorError, ValueError):
    """A parameter is wrong: names the field, the value and what is allowed."""

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        super().__init__(f"operator parameter {field!r} = {value!r} is not allowed; "
                         f"allowed: {allowed}")
        self.field = field
        self.value = value
        self.allowed = allowed


class OperatorPayloadError(OperatorError):
    """A recorded or received payload cannot be decoded into an OperatorSample."""


def default_finger_names(m: int) -> tuple[str, ...]:
    """Names for M fingertips: thumb, index, middle, ring, little, then finger5, finger6, ..."""
    if m < 1:
        raise OperatorConfigError("n_fingers", m, "an integer >= 1")
    return tuple(DEFAULT_FINGER_NAMES[i] if i < len(DEFAULT_FINGER_NAMES) else f"finger{i}"
                 for i in range(m))


class HandPose(NamedTuple):
    """A tracked hand frame in the world: position (3,) [m], quaternion (4,) [w, x, y, z]."""

    position: np.ndarray  # (3,)
    quat: np.ndarray  # (4,) wxyz, unit


@dataclass(frozen=True, eq=False)
class OperatorSample:
    """One tracked frame of the operator's hand.

    t: sample time [s] on the source's monotonic clock (for local sources the host's
       time.monotonic(); a remote tracker's own clock otherwise; see t_rx).
    fingertips: (M, 3) fingertip positions x_i^h [m, world]; rows of untracked fingers are NaN.
    fingertip_names: M names, e.g. ("thumb", "index").
    valid_mask: (M,) bool, per-finger tracking validity (False when untracked or not finite).
    seq: per-source sequence number (gaps = lost frames).
    hand_pose: optional tracked hand frame (needed for cooperative rotation, docs/controller.md,
    care item 6). t_rx: receipt time [s, host time.monotonic()]; NaN means "same clock as t".
    phase: a label from the source (the scripted operator's phase name; "" otherwise).
    """

    t: float
    fingertips: np.ndarray  # (M, 3)
    fingertip_names: tuple[str, ...]
    valid_mask: np.ndarray  # (M,) bool
    seq: int = 0
    hand_pose: HandPose | None = None
    t_rx: float = math.nan
    phase: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready form (:func:`sample_to_dict`): the /operator recording message."""
        return sample_to_dict(self)

    def __post_init__(self) -> None:
        tips = np.asarray(self.fingertips, dtype=float)
        if tips.ndim != 2 or tips.shape[1] != 3 or tips.shape[0] < 1:
            raise OperatorConfigError("fingertips", tips.shape, "an (M, 3) array, M >= 1")
        mask = np.asarray(self.valid_mask, dtype=bool).reshape(-1)
        if mask.shape[0] != tips.shape[0]:
            raise OperatorConfigError("valid_mask", mask.shape, f"({tips.shape[0]},)")
        mask = mask & np.all(np.isfinite(tips), axis=1)
        names = tuple(self.fingertip_names)
        if len(names) != tips.shape[0]:
            raise OperatorConfigError("fingertip_names", names, f"{tips.shape[0]} names")
        tips = tips.copy()
        tips.setflags(write=False)
        mask.setflags(write=False)
        object.__setattr__(self, "fingertips", tips)
        object.__setattr__(self, "valid_mask", mask)
        object.__setattr__(self, "fingertip_names", names)
        if self.hand_pose is not None:
            pos = np.asarray(self.hand_pose[0], dtype=float).reshape(3)
            quat = np.asarray(self.hand_pose[1], dtype=float).reshape(4)
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
                object.__setattr__(self, "hand_pose", None)
            else:
                object.__setattr__(self, "hand_pose", HandPose(pos, quat))

    @property
    def m(self) -> int:
        """Number of fingertips M."""
        return int(self.fingertips.shape[0])

    @property
    def valid(self) -> bool:
        """True when every fingertip is tracked (the forward mapping needs all M points)."""
        return bool(np.all(self.valid_mask))

    @property
    def receipt_time(self) -> float:
        """t_rx when set, else t [s]."""
        return self.t if math.isnan(self.t_rx) else self.t_rx


def is_stale(sample: OperatorSample | None, now: float, timeout: float) -> bool:
    """True when there is no sample or it is older than `timeout` [s] at `now` [s, monotonic].

    Age is measured from the receipt time (t_rx) when the source set one, so a remote
    tracker's clock offset does not matter. A sample from the future (clock skew) is not stale.
    """
    if sample is None:
        return True
    if not timeout > 0.0:
        raise OperatorConfigError("timeout", timeout, "a positive number of seconds")
    return (now - sample.receipt_time) > timeout


def should_freeze(sample: OperatorSample | None, now: float, timeout: float) -> bool:
    """The safety rules (docs/session.md): stale or untracked input freezes the object reference
    (v_c^d = 0)."""
    return sample is None or is_stale(sample, now, timeout) or not sample.valid


# ---------------------------------------------------------------- dict form (JSON, recording)

def _num_list(a: np.ndarray) -> list[Any]:
    """Array to nested lists with NaN/inf as None (JSON has no NaN)."""
    arr = np.asarray(a, dtype=float)
    out = np.where(np.isfinite(arr), arr, np.nan).tolist()

    def fix(x: Any) -> Any:
        if isinstance(x, list):
            return [fix(y) for y in x]
        return None if (isinstance(x, float) and math.isnan(x)) else x

    return fix(out)


def sample_to_dict(sample: OperatorSample) -> dict[str, Any]:
    """The JSON-ready dict of a sample (the /operator recording message and JSON payload)."""
    d: dict[str, Any] = {
        "t": float(sample.t),
        "seq": int(sample.seq),
        "names": list(sample.fingertip_names),
        "fingertips": _num_list(sample.fingertips),
        "valid": [bool(v) for v in sample.valid_mask],
        "phase": sample.phase,
    }
    if not math.isnan(sample.t_rx):
        d["t_rx"] = float(sample.t_rx)
    if sample.hand_pose is not None:
        d["hand"] = {"position": _num_list(sample.hand_pose.position),
                     "quat": _num_list(sample.hand_pose.quat)}
    return d


def _as_array(value: Any, shape: tuple[int, ...], field_name: str) -> np.ndarray:
    try:
        arr = np.array([[math.nan if v is None else v for v in row] for row in value]
                       if len(shape) == 2 else
                       [math.nan if v is None else v for v in value], dtype=float)
    except (TypeError, ValueError) as exc:
        raise OperatorPayloadError(f"field {field_name!r}: {exc}") from exc
    if len(shape) == 2 and (arr.ndim != 2 or arr.shape[1] != shape[1]):
        raise OperatorPayloadError(f"field {field_name!r} has shape {arr.shape}, "
                                   f"expected (M, {shape[1]})")
    if len(shape) == 1 and arr.shape != shape:
        raise OperatorPayloadError(f"field {field_name!r} has shape {arr.shape}, "
                                   f"expected {shape}")
    return arr


def sample_from_dict(d: dict[str, Any], *, t_rx: float | None = None,
                     default_names: tuple[str, ...] | None = None) -> OperatorSample:
    """Inverse of `sample_to_dict`; raises OperatorPayloadError on a malformed dict.

    Required: "fingertips" (M×3, null = untracked). Optional: "t" (default: t_rx or now),
    "seq" (0), "names" (default_names or thumb/index/...), "valid" (all true), "hand"
    {"position": [3], "quat": [4] wxyz}, "phase", "t_rx".
    """
    if not isinstance(d, dict):
        raise OperatorPayloadError(f"expected a JSON object, got {type(d).__name__}")
    if "fingertips" not in d:
        raise OperatorPayloadError("field 'fingertips' is missing")
    tips = _as_array(d["fingertips"], (0, 3), "fingertips")
    m = tips.shape[0]
    if m < 1:
        raise OperatorPayloadError("field 'fingertips' is empty")
    names_raw = d.get("names")
    if names_raw is None:
        names = (default_names if default_names is not None and len(default_names) == m
                 else default_finger_names(m))
    else:
        names = tuple(str(n) for n in names_raw)
        if len(names) != m:
            raise OperatorPayloadError(f"field 'names' has {len(names)} entries, expected {m}")
    valid_raw = d.get("valid")
    if valid_raw is None:
        mask = np.ones(m, dtype=bool)
    else:
        if not isinstance(valid_raw, list | tuple) or len(valid_raw) != m:
            raise OperatorPayloadError(f"field 'valid' must be {m} booleans")
        mask = np.array([bool(v) for v in valid_raw], dtype=bool)
    hand = None
    if d.get("hand") is not None:
        h = d["hand"]
        if not isinstance(h, dict):
            raise OperatorPayloadError("field 'hand' must be an object")
        hand = HandPose(_as_array(h.get("position"), (3,), "hand.position"),
                        _as_array(h.get("quat"), (4,), "hand.quat"))
    rx = d.get("t_rx", math.nan) if t_rx is None else t_rx
    t = d.get("t")
    if t is None:
        t = time.monotonic() if math.isnan(float(rx)) else rx
    try:
        seq = int(d.get("seq", 0))
        t = float(t)
        rx = float(rx)
    except (TypeError, ValueError) as exc:
        raise OperatorPayloadError(f"fields 't'/'seq'/'t_rx': {exc}") from exc
    if not math.isfinite(t):
        raise OperatorPayloadError(f"field 't' = {t} is not finite")
    return OperatorSample(t=t, fingertips=tips, fingertip_names=names, valid_mask=mask,
                          seq=seq, hand_pose=hand, t_rx=rx, phase=str(d.get("phase", "")))


# ---------------------------------------------------------------- the source interface

@dataclass
class SourceStats:
    """Counters of a source: samples delivered, sequence gaps, invalid (untracked) samples,
    bad payloads (undecodable), last receipt time [s, monotonic]."""

    samples: int = 0
    gaps: int = 0
    invalid: int = 0
    bad_payloads: int = 0
    last_rx: float = math.nan
    extra: dict[str, int] = field(default_factory=dict)


class OperatorSource(ABC):
    """A source of operator samples. A context manager; close() is idempotent.

    Subclasses implement `_start()`/`_close()` and either feed `_publish(sample)` from their
    own thread or override `latest()`. `latest()` never blocks and returns the newest sample
    (or None before the first one).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: OperatorSample | None = None
        self._stats = SourceStats()
        self._last_seq: int | None = None
        self._started = False
        self._closed = False

    # -- lifecycle
    def start(self) -> None:
        """Start delivering samples (idempotent)."""
        if self._closed:
            raise OperatorError(f"{type(self).__name__} is closed; create a new one")
        if not self._started:
            self._started = True
            self._start()

    def close(self) -> None:
        """Stop and release everything (idempotent, safe after a failed start)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close()
        finally:
            self._started = False

    def __enter__(self) -> OperatorSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:  # noqa: B027 - optional hook
        """Subclass hook: open connections, start threads."""

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Subclass hook: stop threads, close connections."""

    # -- samples
    def latest(self) -> OperatorSample | None:
        """The newest sample, or None before the first (never a queue, never blocks long)."""
        with self._lock:
            return self._latest

    def age(self, now: float | None = None) -> float:
        """Age [s] of the latest sample at `now` (default time.monotonic()); inf if none."""
        s = self.latest()
        if s is None:
            return math.inf
        return (time.monotonic() if now is None else now) - s.receipt_time

    @property
    def stats(self) -> SourceStats:
        """A copy of the counters."""
        with self._lock:
            s = self._stats
            return SourceStats(s.samples, s.gaps, s.invalid, s.bad_payloads, s.last_rx,
                               dict(s.extra))

    def _publish(self, sample: OperatorSample) -> None:
        """Make `sample` the latest and count it (call from any thread)."""
        with self._lock:
            st = self._stats
            st.samples += 1
            if not sample.valid:
                st.invalid += 1
            if self._last_seq is not None and sample.seq > self._last_seq + 1:
                st.gaps += sample.seq - self._last_seq - 1
            self._last_seq = sample.seq
            st.last_rx = sample.receipt_time
            self._latest = sample

    def _count_bad(self) -> None:
        with self._lock:
            self._stats.bad_payloads += 1

    @abstractmethod
    def describe(self) -> str:
        """One line naming the source and its settings (for logs and `--help` output)."""


@runtime_checkable
class SteppedSource(Protocol):
    """A source the session steps on its own clock (the scripted operator with
    ``threaded=False``, a replay, a dropout wrapper) instead of reading ``latest()``."""

    def step(self, t: float) -> OperatorSample | None:
        """The sample at session time ``t`` [s]."""
        ...


@runtime_checkable
class FeedbackSink(Protocol):
    """A source that is told the forces its thimbles render (the scripted operator regulates
    its squeeze on them)."""

    def feedback(self, forces_n: Sequence[float] | np.ndarray, t: float | None = None) -> None:
        """The thimbles' measured forces [N], in fingertip order, at session time ``t``."""
        ...
