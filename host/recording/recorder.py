"""Record every stream of a session into one MCAP file (JSON messages, a JSON schema per channel).

The format is described in docs/recording.md. In short: one MCAP file, one channel per stream
(`/operator`, `/subtask/command`, `/robots/state`, `/robots/wrench`, `/thimble/<name>/command`,
`/thimble/<name>/state`, ...), message encoding "json", schema encoding "jsonschema" (a schema
per channel, given or inferred from the channel's first message), log time = wall-clock
nanoseconds since the Unix epoch: the session's start (``time_origin_ns`` in the "session"
metadata, with the host and the versions) plus its time stamp t. NaN and infinity are written
as null (JSON has none). Foxglove and the `mcap` CLI open it directly.

`Recorder` is thread-safe (one lock around the writer) and closes cleanly on error: leaving
the `with` block, or close(), writes the summary and footer. `read_recording` reads a file back
into {channel: [(t, message), ...]}, and also reads what it can of a file whose writer died
before closing it.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
import platform
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import IO, Any, Protocol, Self, runtime_checkable

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from host.errors import BridgeError

log = logging.getLogger(__name__)

FORMAT_NAME = "thimble-host-recording"
FORMAT_VERSION = 2  # 2: wall-clock log times (time_origin_ns); 1: session seconds from 0
PROFILE = ""  # no ROS profile: plain JSON channels
OPERATOR_CHANNEL = "/operator"
#: a message on this channel says how many messages were dropped before the recorder
#: (host.recording.process): the recording is then incomplete
DROPPED_CHANNEL = "/recording/dropped"
#: the first bytes of every MCAP file
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Schema of the /operator channel (``OperatorSample.to_dict`` of host.operators.base).
OPERATOR_SCHEMA: dict[str, Any] = {
    "title": "OperatorSample",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "sample time [s], source monotonic clock"},
        "t_rx": {"type": "number", "description": "receipt time [s], host monotonic clock"},
        "seq": {"type": "integer"},
        "names": {"type": "array", "items": {"type": "string"}},
        "fingertips": {"type": "array", "description": "(M, 3) positions [m, world]",
                       "items": {"type": "array", "items": {"type": ["number", "null"]}}},
        "valid": {"type": "array", "items": {"type": "boolean"}},
        "phase": {"type": "string"},
        "hand": {"type": "object", "properties": {
            "position": {"type": "array", "items": {"type": ["number", "null"]}},
            "quat": {"type": "array", "description": "w, x, y, z",
                     "items": {"type": ["number", "null"]}}}},
    },
    "required": ["t", "seq", "names", "fingertips", "valid"],
}


@runtime_checkable
class Recordable(Protocol):
    """A message that gives its own JSON-ready form (an operator sample, say); the recorder
    needs nothing else of its type."""

    def to_dict(self) -> dict[str, Any]: ...


@runtime_checkable
class TimedSample(Recordable, Protocol):
    """A recordable sample with its receipt time (``write_operator``)."""

    @property
    def receipt_time(self) -> float: ...


class RecordingError(BridgeError):
    """Root of the errors the recording module raises on purpose."""


# ---------------------------------------------------------------- JSON conversion (pure)

_FAST_FLOATS = (np.dtype(np.float64), np.dtype(np.float32))


def to_jsonable(obj: Any) -> Any:
    """Convert numpy arrays/scalars, dataclasses, enums (to their names), tuples and bytes to
    JSON types.

    Non-finite floats become None (null). Dict keys become strings. The plain JSON types are
    dispatched on their exact type first (a recorded scene is thousands of them per message;
    subclasses such as IntEnum take the general path below).
    """
    t = type(obj)
    if t is float:
        return obj if math.isfinite(obj) else None
    if t is dict:
        return {(k if type(k) is str else str(k)): to_jsonable(v) for k, v in obj.items()}
    if t is list or t is tuple:
        return [to_jsonable(v) for v in obj]
    if t is str or t is int or t is bool:
        return obj
    return _to_jsonable_other(obj)


def _to_jsonable_other(obj: object) -> Any:
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, enum.Enum):  # by name: a viewer shows "ACTIVE", not 1
        return str(obj.name)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        if obj.dtype in _FAST_FLOATS and bool(np.isfinite(obj).all()):
            return obj.tolist()  # every element finite: nothing to replace by null
        if obj.dtype.kind in "fc":
            return to_jsonable(obj.astype(float).tolist())
        return obj.tolist()
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, Recordable):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, bytes | bytearray):
        return bytes(obj).hex()
    raise RecordingError(f"value of type {type(obj).__name__} cannot be recorded as JSON; "
                         "allowed: numbers, strings, bools, None, lists, dicts, numpy arrays, "
                         "dataclasses, enums")


def infer_schema(value: object, title: str | None = None) -> dict[str, Any]:
    """A JSON schema describing a JSON-ready value (numbers nullable, since NaN -> null)."""
    if isinstance(value, bool):
        s: dict[str, Any] = {"type": "boolean"}
    elif isinstance(value, int):
        s = {"type": ["integer", "null"]}
    elif isinstance(value, float):
        s = {"type": ["number", "null"]}
    elif isinstance(value, str):
        s = {"type": "string"}
    elif value is None:
        s = {}
    elif isinstance(value, list):
        first = next((v for v in value if v is not None), None)
        s = {"type": "array", "items": infer_schema(first) if first is not None else {}}
    elif isinstance(value, dict):
        s = {"type": "object", "properties": {k: infer_schema(v) for k, v in value.items()}}
    else:
        raise RecordingError(f"cannot infer a schema for {type(value).__name__}")
    if title is not None:
        s = {"title": title, **s}
    return s


def encode_message(message: object) -> bytes:
    """JSON bytes of a message (after `to_jsonable`)."""
    return json.dumps(to_jsonable(message), allow_nan=False, separators=(",", ":")).encode()


def encode_json_message(message: dict[str, Any]) -> bytes:
    """JSON bytes of a message built from plain JSON types only (dict, list, str, int, float,
    bool, None: no numpy, no enums), encoded without the `to_jsonable` walk; a message that
    is not (a NaN, an array) takes `encode_message`'s path, so the bytes are the same."""
    try:
        return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
    except (TypeError, ValueError):
        return encode_message(message)


def time_to_ns(t: float) -> int:
    """Session time [s] -> MCAP log time [ns]; raises RecordingError if negative or not finite."""
    if not (isinstance(t, int | float | np.floating | np.integer) and math.isfinite(t)
            and t >= 0):
        raise RecordingError(f"time stamp t = {t!r} is not allowed; allowed: a finite "
                             "number of seconds >= 0")
    return int(round(float(t) * 1e9))


def check_channel(channel: str) -> None:
    if not isinstance(channel, str) or not channel.startswith("/") or len(channel) < 2:
        raise RecordingError(f"channel {channel!r} is not allowed; allowed: a topic name "
                             "starting with '/', e.g. '/operator'")


def session_metadata(time_origin_ns: int) -> dict[str, str]:
    """When, where and with what a session ran (strings, for the MCAP "session" record)."""
    from importlib.metadata import PackageNotFoundError, version

    def v(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    start = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(time_origin_ns / 1e9))
    return {
        "time_origin_ns": str(time_origin_ns),
        "start_time_utc": f"{start}.{time_origin_ns % 1_000_000_000 // 1_000_000:03d}Z",
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": json.dumps({d: v(d) for d in ("thimble-host", "pi-thimble", "mujoco",
                                                  "eclipse-zenoh", "mcap", "numpy")}),
    }


# ---------------------------------------------------------------- writing

@runtime_checkable
class MessageSink(Protocol):
    """What the session writes on: a recorder (`Recorder`, `RecorderProcess`) or a tap
    around one (the scene, the live view)."""

    def write(self, channel: str, t: float, message: object) -> None: ...

    @property
    def counts(self) -> dict[str, int]: ...


class RecorderBase:
    """What every recorder shares (`Recorder`, and `host.recording.process`'s one):
    the operator channel, the per-channel counts and the context manager. A subclass sets
    ``_lock`` and ``_counts`` and implements ``write`` and ``close``."""

    _lock: threading.Lock
    _counts: dict[str, int]

    def write(self, channel: str, t: float, message: object) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def write_operator(self, sample: TimedSample, t: float | None = None) -> None:
        """Record an operator sample on /operator (t defaults to the sample's receipt time)."""
        self.write(OPERATOR_CHANNEL, sample.receipt_time if t is None else t, sample)

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per channel so far."""
        with self._lock:
            return dict(self._counts)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Recorder(RecorderBase):
    """Writes one MCAP recording. A context manager; thread-safe `write`; idempotent close.

    path: the .mcap file to create (parent folders are created).
    metadata: strings stored as the MCAP metadata record "session" (e.g. the config).
    compression: "zstd" (default), "lz4" or "none".
    chunk_size: bytes per chunk [B]; smaller chunks reach the disk sooner.
    time_origin_ns: wall-clock time [ns since the Unix epoch] of session time 0 (default: now);
    every log time is ``time_origin_ns + round(t · 1e9)``.
    """

    def __init__(self, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None,
                 compression: str = "zstd", chunk_size: int = 256 * 1024,
                 time_origin_ns: int | None = None) -> None:
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
        if compression not in comp:
            raise RecordingError(f"compression {compression!r} is not allowed; allowed: "
                                 f"{sorted(comp)}")
        self.path = Path(path)
        self.time_origin_ns = int(time.time_ns() if time_origin_ns is None else time_origin_ns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file: IO[bytes] | None = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._writer: Writer | None = Writer(self._file, chunk_size=chunk_size,
                                                 compression=comp[compression])
            self._writer.start(profile=PROFILE, library=f"{FORMAT_NAME}/{FORMAT_VERSION}")
            meta = {"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION),
                    **session_metadata(self.time_origin_ns)}
            for k, v in (metadata or {}).items():
                meta[str(k)] = v if isinstance(v, str) else json.dumps(to_jsonable(v))
            self._writer.add_metadata("session", meta)
        except BaseException:
            self._file.close()
            self._file = None
            raise
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    # -- channels
    def register(self, channel: str, schema: Mapping[str, Any] | None = None,
                 example: object = None, schema_name: str | None = None) -> None:
        """Declare a channel with a JSON schema (or one inferred from `example`); idempotent.
        ``schema_name``: the schema's name (default: the topic, '/robots/state' →
        'robots.state'); a well-known one such as 'foxglove.FrameTransforms' lets viewers
        recognise the messages."""
        check_channel(channel)
        with self._lock:
            self._register_locked(channel, schema, example, schema_name)

    def _register_locked(self, channel: str, schema: Mapping[str, Any] | None,
                         example: object, schema_name: str | None = None) -> int:
        if channel in self._channels:
            return self._channels[channel]
        w = self._require_open()
        if schema is None:
            schema = (OPERATOR_SCHEMA if channel == OPERATOR_CHANNEL and example is None
                      else infer_schema(to_jsonable(example if example is not None else {}),
                                        title=channel.strip("/").replace("/", ".")))
        schema_id = w.register_schema(name=schema_name or channel.strip("/").replace("/", "."),
                                      encoding="jsonschema",
                                      data=json.dumps(schema).encode())
        cid = w.register_channel(topic=channel, message_encoding="json", schema_id=schema_id,
                                 metadata={"units": "SI", "time": "session seconds (t); log "
                                           "time = time_origin_ns + t"})
        self._channels[channel] = cid
        self._counts[channel] = 0
        self._seq[channel] = 0
        return cid

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise RecordingError(f"recording {self.path} is closed")
        return self._writer

    # -- messages
    def write(self, channel: str, t: float, message: object) -> None:
        """Record `message` (a dict, dataclass or `Recordable`) on `channel` at time t [s].

        Thread-safe. The first message on an undeclared channel defines its inferred schema.
        """
        self._write_data(channel, t, encode_message(message), message)

    def write_json(self, channel: str, t: float, message: dict[str, Any]) -> None:
        """`write` for a message of plain JSON types only (`encode_json_message`): a scene of
        hundreds of numbers per message skips the conversion walk."""
        self._write_data(channel, t, encode_json_message(message), message)

    def _write_data(self, channel: str, t: float, data: bytes, message: object) -> None:
        check_channel(channel)
        ns = self.time_origin_ns + time_to_ns(t)
        with self._lock:
            cid = self._register_locked(channel, None,
                                        None if isinstance(message, Recordable)
                                        and channel == OPERATOR_CHANNEL else message)
            w = self._require_open()
            w.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=data,
                          sequence=self._seq[channel])
            self._seq[channel] += 1
            self._counts[channel] += 1
            if self._file is not None:
                self._file.flush()  # finished chunks reach the OS (a no-op most of the time)

    @property
    def closed(self) -> bool:
        return self._writer is None

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        with self._lock:
            w, f = self._writer, self._file
            self._writer, self._file = None, None
        if w is None:
            return
        try:
            w.finish()
        finally:
            if f is not None:
                f.close()
        log.info("recording %s closed: %d messages on %d channels", self.path,
                 sum(self._counts.values()), len(self._counts))

    def __del__(self) -> None:  # last resort: never leave a file without its footer
        if getattr(self, "_writer", None) is None:
            return  # closed, or the constructor failed before there was a file
        try:
            self.close()
        except Exception as exc:  # noqa: BLE001 - nothing more to do at interpreter exit
            log.debug("recording %s: close at exit failed: %s", getattr(self, "path", "?"), exc)


# ---------------------------------------------------------------- reading

def _read_raw(path: Path, topics: Iterable[str] | None) -> list[tuple[str, int, bytes]]:
    """(topic, log_time [ns], data) of every message; an unfinished file is read sequentially."""
    topics = list(topics) if topics is not None else None
    try:
        with open(path, "rb") as f:
            return [(ch.topic, msg.log_time, msg.data) for _s, ch, msg in
                    make_reader(f).iter_messages(topics=topics, log_time_order=True)]
    except Exception as exc:  # noqa: BLE001 - unfinished file: read sequentially below
        log.warning("%s has no valid summary (%s); reading it sequentially", path, exc)
    out: list[tuple[str, int, bytes]] = []
    wanted = set(topics) if topics is not None else None
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message) and r.channel_id in channels:
                    topic = channels[r.channel_id]
                    if wanted is None or topic in wanted:
                        out.append((topic, r.log_time, r.data))
        except Exception as exc:  # noqa: BLE001 - truncated tail
            log.warning("%s ends early (%r); returning what was read", path, exc)
    return out


def time_origin_ns(path: str | os.PathLike[str]) -> int:
    """The wall-clock time [ns] of session time 0 from the "session" metadata (written first,
    so an unfinished file has it too); 0 for a format-1 file (log time = session time)."""
    try:
        with open(path, "rb") as f:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Metadata) and r.name == "session":
                    return int(r.metadata.get("time_origin_ns", 0))
                if isinstance(r, Message):
                    break
    except Exception as exc:  # noqa: BLE001 - a damaged start: treat as format 1
        log.debug("recording %s: no time origin read (%s): format 1 assumed", path, exc)
    return 0


def read_recording(path: str | os.PathLike[str], channels: Iterable[str] | None = None, *,
                   where: Callable[[str], bool] | None = None
                   ) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """Read a recording: {channel: [(t [s], message dict), ...]} in time order per channel;
    t is session time (log time minus ``time_origin_ns``) for old and new files alike. Only
    the ``channels`` named, and of those only the ones ``where`` keeps (decoding the JSON is
    most of the cost: a reader that needs a few channels names them)."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording {p} does not exist")
    origin = time_origin_ns(p)
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {}
    for topic, ns, data in _read_raw(p, channels):
        if where is not None and not where(topic):
            continue
        out.setdefault(topic, []).append(((ns - origin) / 1e9, json.loads(data)))
    for msgs in out.values():
        msgs.sort(key=lambda x: x[0])  # stable: equal times keep file order
    return out


def is_complete(path: str | os.PathLike[str]) -> tuple[bool, str]:
    """(True, "") when the recording was closed (summary and footer present and readable),
    else (False, why): a writer that died leaves a file readable only up to its last chunk."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - any reader complaint means "not finished"
        return False, "no valid summary and footer: the writer did not close it"
    if summary is None:
        return False, "no summary section (the writer did not close it)"
    dropped = [cid for cid, ch in summary.channels.items() if ch.topic == DROPPED_CHANNEL]
    if dropped:
        return False, ("messages were dropped before they reached the recorder (see the "
                       f"{DROPPED_CHANNEL} channel)")
    return True, ""


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """The metadata records of a recording ({"session": {...}})."""
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def read_schemas(path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """{channel: JSON schema} of a finished recording."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise RecordingError(f"recording {path} has no summary (not closed?)")
    return {ch.topic: json.loads(summary.schemas[ch.schema_id].data)
            for ch in summary.channels.values()}
