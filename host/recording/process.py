"""A `Recorder` in its own process: the session loop hands each message over, the child
process encodes it (JSON) and writes the MCAP file.

Encoding and writing took about a quarter of the 1 kHz session loop at N = 6 (a /subtask/state
message at N = 6: ≈ 210 µs of JSON against ≈ 30 µs to pickle it). `RecorderProcess` has the
`Recorder`'s interface (``write``, ``write_json``, ``write_operator``, ``register``,
``counts``, ``closed``, ``close``, ``path``, ``time_origin_ns``, a context manager), and the
file it writes is the same: the child runs a `Recorder`.

The hand-over: each call is pickled at once (so a message's arrays are copied when ``write``
returns, as the in-process `Recorder` encodes them at once) and sent as one length-prefixed
frame on the child's standard input; a full pipe blocks the writer (back pressure, nothing is
dropped). Channel names and time stamps are checked in the caller, with the `Recorder`'s
errors. What fails in the child (a message that cannot be encoded) is reported back on its
standard output and raised as `RecordingError` by the next call, and by ``close``.

The child is this module run as ``python -m host.recording.process``. It ignores
SIGINT (the session's Ctrl-C stops the session, which then closes the recording); when its
input ends — ``close`` or a parent that died — it writes the summary and footer and exits.
``close`` waits for that (``close_timeout_s``) and kills the child if it does not finish.
"""

from __future__ import annotations

import json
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

from host.recording.recorder import (
    Recorder,
    RecorderBase,
    RecordingError,
    _check_channel,
    time_to_ns,
)

__all__ = ["RecorderProcess"]

_FRAME = struct.Struct("<I")  # little-endian payload length [B]


class RecorderProcess(RecorderBase):
    """A `Recorder` whose encoding and writing run in a child process (module docstring).

    Takes the `Recorder`'s arguments (path, metadata, compression, chunk_size,
    time_origin_ns); the constructor returns once the child has created the file, and raises
    RecordingError with the child's reason if it could not.
    """

    def __init__(self, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None,
                 compression: str = "zstd", chunk_size: int = 256 * 1024,
                 time_origin_ns: int | None = None, start_timeout_s: float = 60.0,
                 close_timeout_s: float = 60.0) -> None:
        self.path = Path(path)
        self.time_origin_ns = int(time.time_ns() if time_origin_ns is None else time_origin_ns)
        self.close_timeout_s = float(close_timeout_s)
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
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
            self._send(("open", spec))
            reply = self._reply(start_timeout_s)
        except BaseException:
            self._kill()
            raise
        if reply.get("op") != "ready":
            self._kill()
            raise RecordingError(reply.get("error") or f"recording {self.path}: the recorder "
                                 "process did not start")

    # -- the pipe
    def _send(self, call: tuple[Any, ...]) -> None:
        data = pickle.dumps(call, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._in.write(_FRAME.pack(len(data)) + data)
            self._in.flush()
        except (BrokenPipeError, OSError) as e:
            raise RecordingError(f"recording {self.path}: the recorder process is gone "
                                 f"(exit code {self._proc.poll()})") from e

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

    def _pending(self) -> bool:
        """Whether a report is waiting (without blocking)."""
        return b"\n" in self._buf or bool(select.select([self._out.fileno()], [], [], 0)[0])

    def _check_reports(self) -> None:
        """Raise the first error the child reported (without waiting)."""
        while self._error is None and self._pending():
            r = self._reply(0.0)
            if r.get("error"):
                self._error = str(r["error"])
            if r.get("op") in ("gone", "closed"):
                self._error = self._error or str(r.get("error") or "the recorder process "
                                                 "ended early")
        if self._error is not None:
            raise RecordingError(self._error)

    # -- the Recorder's interface
    def register(self, channel: str, schema: Mapping[str, Any] | None = None,
                 example: Any = None, schema_name: str | None = None) -> None:
        """`Recorder.register`, in the child."""
        _check_channel(channel)
        with self._lock:
            self._require_open()
            self._send(("register", channel, None if schema is None else dict(schema),
                        example, schema_name))
            self._counts.setdefault(channel, 0)

    def write(self, channel: str, t: float, message: Any) -> None:
        """`Recorder.write`: the message is copied now, encoded and written in the child."""
        self._write("write", channel, t, message)

    def write_json(self, channel: str, t: float, message: dict[str, Any]) -> None:
        """`Recorder.write_json` (a message of plain JSON types only), in the child."""
        self._write("write_json", channel, t, message)

    def _write(self, op: str, channel: str, t: float, message: Any) -> None:
        _check_channel(channel)
        time_to_ns(t)
        with self._lock:
            self._require_open()
            self._check_reports()
            self._send((op, channel, float(t), message))
            self._counts[channel] = self._counts.get(channel, 0) + 1

    def _require_open(self) -> None:
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """End the child's input, wait until it has written the summary and footer
        (idempotent); raises RecordingError if a message failed or the child did not finish."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        error = self._error
        try:
            self._in.close()
        except OSError:
            pass
        deadline = time.monotonic() + self.close_timeout_s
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
        except Exception:  # noqa: BLE001 - nothing sensible to do at interpreter exit
            pass


# ---------------------------------------------------------------- the child

def _report(out: IO[bytes], **fields: Any) -> None:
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
    try:
        while (call := _read_frame(inp)) is not None:
            try:
                if call[0] == "write":
                    rec.write(call[1], call[2], call[3])
                elif call[0] == "write_json":
                    rec.write_json(call[1], call[2], call[3])
                elif call[0] == "register":
                    rec.register(call[1], call[2], call[3], call[4])
            except Exception as e:  # noqa: BLE001 - reported; the recording goes on
                if not failed:
                    _report(out, op="error", error=f"recording {spec['path']}: {call[1]}: "
                            f"{type(e).__name__}: {e}")
                failed = True
    finally:
        rec.close()
        _report(out, op="closed", counts=rec.counts)
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _reports = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever else prints goes to standard error, not into the reports
    sys.exit(child_main(sys.stdin.buffer, _reports))
