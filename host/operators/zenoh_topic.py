"""Operator input from a Zenoh topic that any tracker can publish to.

Key: ``<prefix>/operator/fingertips`` (prefix "pt" by default, as the thimble keys).
Two payload encodings are accepted on the same key; the first byte tells them apart.

Binary, version 1, little-endian (all offsets in bytes):

    off   size   field
    0     2      magic  b"OP" (0x4F 0x50)
    2     1      version u8 = 1
    3     1      flags u8: bit 0 = hand pose present; other bits 0
    4     4      seq u32, per-publisher sequence number
    8     8      t f64 [s], publisher's monotonic clock
    16    2      M u16, number of fingertips (1..64)
    18    2      reserved u16 = 0
    20    24 M   fingertips f64 (M, 3) row-major [m, world]; NaN = untracked
    ..    56     hand pose (only with flag bit 0): position f64 (3,) [m], quat f64 (4,) w,x,y,z
    ..    M      validity u8 per fingertip (1 = tracked, 0 = not)

The payload length must be exactly 20 + 24 M (+ 56) + M. Fingertip names are not carried:
the receiver names them from its configuration (default thumb, index, ...).

JSON (UTF-8, the first non-blank byte is "{"):

    {"seq": 12, "t": 1234.56,                       # optional (seq 0; t = receipt time)
     "fingertips": [[x, y, z], [x, y, z]],          # required, [m]; null entries = untracked
     "names": ["thumb", "index"],                   # optional
     "valid": [true, true],                         # optional, default all true
     "hand": {"position": [x, y, z], "quat": [w, x, y, z]}}   # optional

Bad payloads are counted (stats.bad_payloads) and logged at debug level; they never raise out
of the subscriber callback. The receiver stamps t_rx with its own time.monotonic(), and
staleness is judged on t_rx (a remote tracker's clock need not match ours).
"""

from __future__ import annotations

import json
import logging
import math
import struct
import time
from typing import Any

import numpy as np
import zenoh
from pi_thimble.links.zenoh_link import DEFAULT_PREFIX as ZENOH_LINK_PREFIX
from pi_thimble.zenoh_config import make_config

from host.operators.backends import OperatorContext, ZenohSpec
from host.operators.base import (
    HandPose,
    OperatorConfigError,
    OperatorPayloadError,
    OperatorSample,
    OperatorSource,
    default_finger_names,
    sample_from_dict,
    sample_to_dict,
)

log = logging.getLogger(__name__)

MAGIC = b"OP"
VERSION = 1
FLAG_HAND = 0x01
MAX_FINGERS = 64
HEADER = struct.Struct("<2sBBIdHH")  # magic, version, flags, seq, t, M, reserved
HAND = struct.Struct("<7d")
DEFAULT_PREFIX = ZENOH_LINK_PREFIX  # one prefix for thimbles and operator input ("pt")


def operator_key(prefix: str = DEFAULT_PREFIX) -> str:
    """The key expression ``<prefix>/operator/fingertips``."""
    if not prefix or any(c in prefix for c in "*$#? ") or prefix.startswith("/") \
            or prefix.endswith("/"):
        raise OperatorConfigError("prefix", prefix, "a non-empty key prefix without wildcards "
                                  "or leading/trailing '/'")
    return f"{prefix}/operator/fingertips"


# ---------------------------------------------------------------- payloads (pure)

def encode_binary(sample: OperatorSample) -> bytes:
    """The binary payload (layout in the module docstring) of a sample."""
    m = sample.m
    if m > MAX_FINGERS:
        raise OperatorConfigError("M", m, f"1..{MAX_FINGERS} fingertips")
    flags = FLAG_HAND if sample.hand_pose is not None else 0
    parts = [HEADER.pack(MAGIC, VERSION, flags, sample.seq & 0xFFFFFFFF, float(sample.t), m, 0),
             np.ascontiguousarray(sample.fingertips, dtype="<f8").tobytes()]
    if sample.hand_pose is not None:
        parts.append(HAND.pack(*sample.hand_pose.position, *sample.hand_pose.quat))
    parts.append(np.asarray(sample.valid_mask, dtype=np.uint8).tobytes())
    return b"".join(parts)


def encode_json(sample: OperatorSample) -> bytes:
    """The JSON payload of a sample (NaN as null)."""
    d = sample_to_dict(sample)
    d.pop("t_rx", None)
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def decode_binary(data: bytes, *, t_rx: float = math.nan,
                  names: tuple[str, ...] | None = None) -> OperatorSample:
    """Decode a binary payload; raises OperatorPayloadError naming what is wrong."""
    if len(data) < HEADER.size:
        raise OperatorPayloadError(f"payload of {len(data)} bytes is shorter than the "
                                   f"{HEADER.size}-byte header")
    magic, version, flags, seq, t, m, _res = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise OperatorPayloadError(f"magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise OperatorPayloadError(f"version {version} is not supported; allowed: {VERSION}")
    if flags & ~FLAG_HAND:
        raise OperatorPayloadError(f"flags 0x{flags:02x} has unknown bits; allowed: 0x01")
    if not 1 <= m <= MAX_FINGERS:
        raise OperatorPayloadError(f"M = {m} is not allowed; allowed: 1..{MAX_FINGERS}")
    has_hand = bool(flags & FLAG_HAND)
    expected = HEADER.size + 24 * m + (HAND.size if has_hand else 0) + m
    if len(data) != expected:
        raise OperatorPayloadError(f"payload length {len(data)} != {expected} for M = {m}"
                                   f"{' with hand pose' if has_hand else ''}")
    if not math.isfinite(t):
        raise OperatorPayloadError(f"t = {t} is not finite")
    off = HEADER.size
    tips = np.frombuffer(data, dtype="<f8", count=3 * m, offset=off).reshape(m, 3)
    off += 24 * m
    hand = None
    if has_hand:
        v = np.array(HAND.unpack_from(data, off))
        hand = HandPose(v[:3], v[3:])
        off += HAND.size
    raw_valid = np.frombuffer(data, dtype=np.uint8, count=m, offset=off)
    if np.any(raw_valid > 1):
        raise OperatorPayloadError(f"validity bytes {raw_valid.tolist()} must be 0 or 1")
    nm = names if names is not None and len(names) == m else default_finger_names(m)
    return OperatorSample(t=float(t), fingertips=tips, fingertip_names=nm,
                          valid_mask=raw_valid.astype(bool), seq=int(seq), hand_pose=hand,
                          t_rx=t_rx)


def decode_payload(data: bytes, *, t_rx: float = math.nan,
                   names: tuple[str, ...] | None = None) -> OperatorSample:
    """Decode a binary or JSON payload; raises OperatorPayloadError only."""
    data = bytes(data)
    if data[:1] != MAGIC[:1] and data.lstrip()[:1] == b"{":
        try:
            d: Any = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise OperatorPayloadError(f"JSON payload does not parse: {exc}") from exc
        return sample_from_dict(d, t_rx=t_rx, default_names=names)
    return decode_binary(data, t_rx=t_rx, names=names)


# ---------------------------------------------------------------- Zenoh ends

def make_zenoh_config(connect: tuple[str, ...] = (), listen: tuple[str, ...] = (),
                      mode: str = "peer") -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off (the project's one
    way to build a config, pi_thimble.zenoh_config.make_config)."""
    return make_config(mode=mode, connect=tuple(connect), listen=tuple(listen),
                       multicast_scouting=False)


def publish_operator_sample(session: zenoh.Session, prefix: str, sample: OperatorSample, *,
                            encoding: str = "binary") -> None:
    """Put one sample on ``<prefix>/operator/fingertips`` ("binary" or "json" payload).

    Congestion control "drop" (a late tracker frame is worthless) and express delivery.
    """
    if encoding == "binary":
        payload = encode_binary(sample)
    elif encoding == "json":
        payload = encode_json(sample)
    else:
        raise OperatorConfigError("encoding", encoding, "'binary' or 'json'")
    session.put(operator_key(prefix), payload, congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)


class ZenohOperatorSource(OperatorSource):
    """Subscribes to ``<prefix>/operator/fingertips`` and keeps the latest sample.

    session_or_config: an open zenoh.Session (borrowed, not closed here) or a zenoh.Config
    (a session is opened on start() and closed on close()).
    fingertip_names: names for binary payloads (which carry none); default thumb, index, ...
    """

    def __init__(self, session_or_config: zenoh.Session | zenoh.Config,
                 prefix: str = DEFAULT_PREFIX, *,
                 fingertip_names: tuple[str, ...] | None = None) -> None:
        super().__init__()
        self.key = operator_key(prefix)
        self._names = tuple(fingertip_names) if fingertip_names is not None else None
        self._given = session_or_config
        self._session: zenoh.Session | None = None
        self._own_session = False
        self._sub: zenoh.Subscriber | None = None

    def describe(self) -> str:
        return f"Zenoh topic {self.key}"

    def _start(self) -> None:
        if isinstance(self._given, zenoh.Config):
            self._session = zenoh.open(self._given)
            self._own_session = True
        else:
            self._session = self._given
        self._sub = self._session.declare_subscriber(self.key, self._on_sample)
        log.info("listening for operator input on %s", self.key)

    def _on_sample(self, zsample: zenoh.Sample) -> None:
        t_rx = time.monotonic()
        try:
            s = decode_payload(zsample.payload.to_bytes(), t_rx=t_rx, names=self._names)
        except OperatorPayloadError as exc:
            self._count_bad()
            log.debug("bad operator payload on %s: %s", self.key, exc)
            return
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            self._count_bad()
            log.debug("unexpected error decoding operator payload: %r", exc)
            return
        self._publish(s)

    def _close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception as exc:  # noqa: BLE001 - session may already be closed
                log.debug("undeclare failed: %r", exc)
            self._sub = None
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None


def open_zenoh(spec: ZenohSpec, ctx: OperatorContext) -> ZenohOperatorSource:
    """The ``zenoh`` back end (host.operators.backends): on the context's Zenoh session."""
    if ctx.zenoh_session is None:
        raise OperatorConfigError("--operator", "zenoh", "zenoh with a Zenoh session open "
                                  "(the command opens one)")
    return ZenohOperatorSource(ctx.zenoh_session, ctx.prefix,
                               fingertip_names=ctx.fingertip_names)
