"""A `Recorder` in its own process: the session loop hands each message over, the child
process encodes it (JSON) and writes the MCAP file.

Encoding and writing took about a quarter of the 1 kHz session loop at N = 6 (a /subtask/state
message at N = 6: ≈ 210 µs of JSON against ≈ 30 µs to pickle it). `RecorderProcess` has the
`Recorder`'s interface (``write``, ``write_json``, ``write_operator``, ``register``,
``counts``, ``closed``, ``close``, ``path``, ``time_origin_ns``, a context manager), and the
file it writes is the same: the child runs a `Recorder`.

The hand-over never blocks the caller. Each call is pickled at once (so a message's arrays are
copied when ``write`` returns) into a length-prefixed frame appended to a buffer in memory;
the buffer goes to the child's standard input through a non-blocking pipe, a little at each
call that fills it past ``flush_bytes`` and at every :meth:`RecorderProcess.flush` (the
session calls it once per operator period). When the child cannot keep up (a stalled or
stopped recorder process: the pipe is full) the buffer grows up to ``max_pending_bytes``;
beyond that, and once the child is gone, messages are dropped and counted per channel
(:attr:`RecorderProcess.dropped`). A recording that lost messages is incomplete: ``close``
adds a ``/recording/dropped`` message naming the counts (when the child can still take it),
:func:`host.recording.recorder.is_complete` says so, and the session's summary and the
commands fail loudly (docs/recording.md).

The team's scene (``/tf``, ``/scene``, host.recording.foxglove_scene) is encoded here too: the
loop hands over the bodies' and geoms' poses only (``scene_layout`` once, then
``write_scene``).

Channel names and time stamps are checked in the caller, with the `Recorder`'s errors. What
fails in the child (a message that cannot be encoded) is reported back on its standard output
and raised as `RecordingError` by ``close`` (and by the next ``flush`` that reads it).

The child is this module run as ``python -m host.recording.process``. It ignores SIGINT (the
session's Ctrl-C stops the session, which then closes the recording); when its input ends —
``close`` or a parent that died — it writes the summary and footer and exits. ``close`` waits
for that (``close_timeout_s``) and kills the child if it does not finish.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from host.recording.foxglove_scene import (
    SCENE_CHANNEL,
    TF_CHANNEL,
    SceneFrame,
    SceneLayout,
    register_scene,
    write_scene_frame,
)
from host.recording.recorder import (
    DROPPED_CHANNEL,
    Recorder,
    RecorderBase,
    RecordingError,
    check_channel,
    time_to_ns,
)

__all__ = ["RecorderProcess"]

log = logging.getLogger(__name__)

_FRAME = struct.Struct("<I")  # little-endian payload length [B]
F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)  # Linux
PIPE_BYTES = 1 << 20  #: the hand-over pipe's size (Linux allows 1 MiB unprivileged) [B]


def _plain(message: object) -> object:
    """A dict message with its numpy arrays as lists (also in nested dicts): what the child
    encodes is the same (JSON has no arrays), and ``tolist`` and pickling lists cost a sixth
    of pickling the arrays (a /subtask/state message: 5 µs against 32 µs here)."""
    if type(message) is not dict:
        return message
    return {k: v.tolist() if type(v) is np.ndarray else _plain(v) if type(v) is dict else v
            for k, v in message.items()}


def _frame(call: tuple[object, ...]) -> bytes:
    data = pickle.dumps(call, protocol=pickle.HIGHEST_PROTOCOL)
    return _FRAME.pack(len(data)) + data


class RecorderProcess(RecorderBase):
    """A `Recorder` whose encoding and writing run in a child process (module docstring).

    Takes the `Recorder`'s arguments (path, metadata, compression, chunk_size,
    time_origin_ns); the constructor returns once the child has created the file, and raises
    RecordingError with the child's reason if it could not. ``max_pending_bytes``: the most
    the hand-over holds before it drops messages; ``flush_bytes``: a call that fills it past
    this hands it over at once.
    """

    def __init__(self, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None,
                 compression: str = "zstd", chunk_size: int = 256 * 1024,
                 time_origin_ns: int | None = None, start_timeout_s: float = 60.0,
                 close_timeout_s: float = 60.0, max_pending_bytes: int = 32 * 1024 * 1024,
                 flush_bytes: int = 256 * 1024) -> None:
        self.path = Path(path)
        self.time_origin_ns = int(time.time_ns() if time_origin_ns is None else time_origin_ns)
        self.close_timeout_s = float(close_timeout_s)
        self.max_pending_bytes = int(max_pending_bytes)
        self.flush_bytes = int(flush_bytes)
        # a call this long after the last hand-over hands over too [s]; the session calls
        # flush() every operator period (10 ms), so its writes only enqueue (each os.write
        # wakes the child: 100 a second, not one per message)
        self.flush_s = 0.02
        self._last_drain = time.monotonic()
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._pending = bytearray()  # frames not yet handed over, from _head on
        self._head = 0
        self._pending_peak = 0
        self._gone: str | None = None  # why the child cannot take more (None: it can)
        self._error: str | None = None
        self._closed = False
        self._buf = b""
        spec = {"path": str(self.path), "metadata": dict(metadata or {}),
                "compression": compression, "chunk_size": chunk_size,
                "time_origin_ns": self.time_origin_ns}
        self._proc = subprocess.Popen(  # noqa: S603 - this interpreter, this module
            [sys.executable, "-m", "host.recording.process"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._in: IO[bytes] = self._proc.stdin
        self._out: IO[bytes] = self._proc.stdout
        try:
            self._in.write(_frame(("open", spec)))
            self._in.flush()
            reply = self._reply(start_timeout_s)
        except BaseException:
            self._kill()
            raise
        if reply.get("op") != "ready":
            self._kill()
            raise RecordingError(reply.get("error") or f"recording {self.path}: the recorder "
                                 "process did not start")
        self._fd = self._in.fileno()
        os.set_blocking(self._fd, False)  # from here on the caller never waits for the child
        with contextlib.suppress(OSError):  # a larger pipe: fewer partial hand-overs
            fcntl.fcntl(self._fd, F_SETPIPE_SZ, PIPE_BYTES)

    # -- the hand-over
    def _enqueue(self, call: tuple[object, ...], channel: str) -> bool:
        """Append one call to the hand-over (lock held); False when it was dropped."""
        data = _frame(call)
        held = len(self._pending) - self._head
        if self._gone is not None or held + len(data) > self.max_pending_bytes:
            self._dropped[channel] = self._dropped.get(channel, 0) + 1
            return False
        self._pending += data
        self._pending_peak = max(self._pending_peak, held + len(data))
        if held + len(data) >= self.flush_bytes or \
                time.monotonic() - self._last_drain >= self.flush_s:
            self._drain()
        return True

    @property
    def _held(self) -> int:
        return len(self._pending) - self._head

    def _drain(self) -> None:
        """Hand over what the pipe takes now, without waiting (lock held)."""
        self._last_drain = time.monotonic()
        while self._held and self._gone is None:
            try:
                with memoryview(self._pending) as whole, whole[self._head:] as view:
                    n = os.write(self._fd, view)
            except BlockingIOError:
                return  # the child is behind: keep it for later
            except OSError as e:  # the child's input is gone: what is held is lost
                self._gone = f"the recorder process is gone ({type(e).__name__}; exit code " \
                             f"{self._proc.poll()})"
                self._dropped["(bytes held when the recorder process went)"] = self._held
                self._clear()
                return
            self._head += n
            if self._head == len(self._pending):
                self._clear()
            elif self._head > (1 << 20) and self._head * 2 > len(self._pending):
                del self._pending[:self._head]  # compact now and then, not per write
                self._head = 0

    def _clear(self) -> None:
        self._pending.clear()
        self._head = 0

    def flush(self) -> None:
        """Hand over what the pipe takes now (never waits); take the child's reports (the
        first error is then :attr:`error`; ``close`` raises it)."""
        with self._lock:
            if self._closed:
                return
            self._drain()
            self._take_reports()

    def _reply(self, timeout_s: float) -> dict[str, Any]:
        """The child's next report line, waiting at most timeout_s (its standard output is
        read unbuffered here, so that select() sees every line not yet taken)."""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            fd = self._out.fileno()
            if not select.select([fd], [], [], max(0.0, left))[0]:
                return {"op": "timeout", "error": f"recording {self.path}: no answer from "
                        f"the recorder process within {timeout_s:g} s"}
            chunk = os.read(fd, 65536)
            if not chunk:
                return {"op": "gone", "error": f"recording {self.path}: the recorder "
                        f"process ended (exit code {self._proc.poll()})"}
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return dict(json.loads(line))

    def _take_reports(self) -> None:
        """Keep the first error the child reported (without waiting)."""
        while self._error is None and (b"\n" in self._buf or select.select(
                [self._out.fileno()], [], [], 0)[0]):
            r = self._reply(0.0)
            if r.get("error"):
                self._error = str(r["error"])
            if r.get("op") in ("gone", "closed"):
                self._error = self._error or str(r.get("error") or "the recorder process "
                                                 "ended early")

    # -- the Recorder's interface
    def register(self, channel: str, schema: Mapping[str, Any] | None = None,
                 example: object = None, schema_name: str | None = None) -> None:
        """`Recorder.register`, in the child."""
        check_channel(channel)
        with self._lock:
            self._require_open()
            self._enqueue(("register", channel, None if schema is None else dict(schema),
                           example, schema_name), channel)
            self._counts.setdefault(channel, 0)

    def write(self, channel: str, t: float, message: object) -> None:
        """`Recorder.write`: the message is copied now, encoded and written in the child."""
        self._write("write", channel, t, message)

    def write_json(self, channel: str, t: float, message: dict[str, Any]) -> None:
        """`Recorder.write_json` (a message of plain JSON types only), in the child."""
        self._write("write_json", channel, t, message)

    def scene_layout(self, layout: SceneLayout) -> None:
        """The team's scene (host.recording.foxglove_scene): its channels, in the child."""
        with self._lock:
            self._require_open()
            self._enqueue(("scene_layout", layout), "/tf")
            for ch in (TF_CHANNEL, SCENE_CHANNEL):
                self._counts.setdefault(ch, 0)

    def write_scene(self, frame: SceneFrame) -> None:
        """One scene sample: ``/tf`` (and ``/scene`` with the geoms), encoded in the child."""
        time_to_ns(frame.t)
        with self._lock:
            self._require_open()
            if self._enqueue(("scene", frame), TF_CHANNEL):
                self._counts[TF_CHANNEL] += 1
                if frame.geom_xpos is not None:
                    self._counts[SCENE_CHANNEL] += 1

    def _write(self, op: str, channel: str, t: float, message: object) -> None:
        check_channel(channel)
        time_to_ns(t)
        with self._lock:
            self._require_open()
            if self._enqueue((op, channel, float(t), _plain(message)), channel):
                self._counts[channel] = self._counts.get(channel, 0) + 1

    def _require_open(self) -> None:
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pid(self) -> int:
        """The recorder process's id (tests stop and kill it)."""
        return int(self._proc.pid)

    @property
    def error(self) -> str | None:
        """The first error the child reported so far (None: none)."""
        return self._error

    @property
    def dropped(self) -> dict[str, int]:
        """Messages dropped in the hand-over, per channel (empty: none)."""
        with self._lock:
            return dict(self._dropped)

    def handover(self) -> dict[str, Any]:
        """The hand-over's figures: dropped per channel, bytes held now and at most, whether
        the child is gone."""
        with self._lock:
            return {"dropped": dict(self._dropped), "dropped_total": sum(self._dropped.values()),
                    "pending_bytes": self._held, "pending_peak_bytes": self._pending_peak,
                    "recorder_gone": self._gone}

    def close(self) -> None:
        """Hand over what is held (waiting up to ``close_timeout_s``), end the child's input,
        wait until it has written the summary and footer (idempotent); raises RecordingError
        if messages were dropped, a message failed or the child did not finish."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            deadline = time.monotonic() + self.close_timeout_s
            if self._dropped and self._gone is None:  # say so in the file itself
                self._pending += _frame(("write", DROPPED_CHANNEL, 0.0, {
                    "dropped": dict(self._dropped), "total": sum(self._dropped.values())}))
            self._drain_until(deadline)
        error = self._error
        if self._dropped:  # the loss first: it is what the user must know
            error = (f"recording {self.path}: {sum(self._dropped.values())} message(s) "
                     f"dropped in the hand-over ({self._dropped})"
                     + (f"; {self._gone}" if self._gone else "")
                     + (f"; {error}" if error else ""))
        try:
            self._in.close()
        except OSError:
            pass
        while True:
            r = self._reply(max(0.0, deadline - time.monotonic()))
            if r.get("error") and error is None:
                error = str(r["error"])
            if r.get("op") in ("closed", "gone", "timeout"):
                break
        try:
            self._proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self._kill()
            error = error or f"recording {self.path}: the recorder process did not finish"
        self._out.close()
        if error is None and self._proc.returncode != 0:
            error = (f"recording {self.path}: the recorder process exited with "
                     f"{self._proc.returncode}")
        if error is not None:
            raise RecordingError(error)

    def _drain_until(self, deadline: float) -> None:
        """Hand over everything held, waiting for the pipe up to ``deadline`` (lock held);
        what is left then is dropped and counted."""
        while self._held and self._gone is None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [self._fd], [], left)[1]:
                self._dropped["(bytes held at close: the recorder process did not take "
                              "them)"] = self._held
                self._clear()
                return
            self._drain()

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        for f in (self._in, self._out):
            try:
                f.close()
            except OSError:
                pass

    def __del__(self) -> None:  # last resort: the child finishes the file when its input ends
        try:
            if not self._closed:
                self.close()
        except Exception as exc:  # noqa: BLE001 - nothing more to do at interpreter exit
            log.debug("recording %s: close at exit failed: %s", self.path, exc)


# ---------------------------------------------------------------- the child

def _report(out: IO[bytes], **fields: object) -> None:
    out.write((json.dumps(fields) + "\n").encode())
    out.flush()


def _read_frame(inp: IO[bytes]) -> Any | None:
    head = inp.read(_FRAME.size)
    if len(head) < _FRAME.size:
        return None  # input ended
    (n,) = _FRAME.unpack(head)
    data = inp.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)  # noqa: S301 - frames from the parent that started us


def child_main(inp: IO[bytes], out: IO[bytes]) -> int:
    """The child's loop: open, then register / write / write_json until the input ends."""
    first = _read_frame(inp)
    if not first or first[0] != "open":
        _report(out, op="error", error="recorder process: no 'open' frame")
        return 2
    spec = first[1]
    try:
        rec = Recorder(spec["path"], metadata=spec["metadata"], compression=spec["compression"],
                       chunk_size=spec["chunk_size"], time_origin_ns=spec["time_origin_ns"])
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        _report(out, op="error", error=f"recording {spec['path']} could not be opened: "
                f"{type(e).__name__}: {e}")
        return 2
    _report(out, op="ready")
    failed = False
    layout: SceneLayout | None = None
    try:
        while (call := _read_frame(inp)) is not None:
            try:
                if call[0] == "write":
                    rec.write(call[1], call[2], call[3])
                elif call[0] == "write_json":
                    rec.write_json(call[1], call[2], call[3])
                elif call[0] == "register":
                    rec.register(call[1], call[2], call[3], call[4])
                elif call[0] == "scene_layout":
                    layout = call[1]
                    register_scene(rec)
                elif call[0] == "scene" and layout is not None:
                    write_scene_frame(rec, layout, call[1])
            except Exception as e:  # noqa: BLE001 - reported; the recording goes on
                if not failed:
                    _report(out, op="error", error=f"recording {spec['path']}: {call[1]}: "
                            f"{type(e).__name__}: {e}")
                failed = True
    finally:
        rec.close()
        _report(out, op="closed", counts=rec.counts)
    return 0


def yield_to_the_loop() -> None:
    """Make this (the recorder) process give way to the session loop: SCHED_BATCH, so the
    kernel never preempts a running task to wake this one, and the loop's hand-over (which
    wakes it) does not lose the CPU to the encoder and count the encoder's time as its own.
    Its share of the CPU is a normal process's (no nice), so it keeps up on a busy machine.
    Where the system refuses, the default policy stays."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux, or not allowed
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    yield_to_the_loop()
    _reports = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever else prints goes to standard error, not into the reports
    sys.exit(child_main(sys.stdin.buffer, _reports))
