"""The host's side of its ROS 2 node process (host.ros2.node): frames handed over without ever
blocking the caller, and what the node receives delivered to a callback.

The hand-over is the recorder process's (host.recording.process): each :meth:`send` pickles its
frame at once into a buffer in memory, which goes to the node's standard input through a
non-blocking pipe, a little at each call and at each :meth:`flush`. When the node cannot keep
up (the pipe is full) the buffer grows up to ``max_pending_bytes``; beyond that, and once the
node is gone, frames are dropped and counted per kind (:attr:`NodeProcess.dropped`): a ROS 2
stream may lose samples, the caller's clock may not. A reader thread takes the node's frames
from its standard output (``ready``, what its subscriptions receive, ``stats`` at the end).
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable
from typing import IO, Any, NotRequired, TypedDict

from host.ros2.env import Ros2Error, node_environment, ros2_python
from host.ros2.wire import NodeConfig, NodeReady, NodeStats, frame, read_frame

__all__ = ["NodeProcess", "Handover", "NodeClosed"]

log = logging.getLogger(__name__)


class Handover(TypedDict):
    """The hand-over's figures: frames sent and dropped per kind."""

    sent: dict[str, int]
    dropped: dict[str, int]
    dropped_total: int
    node_gone: str | None  #: why the node's input failed, if it did
    pending_bytes: NotRequired[int]  #: held, not yet in the pipe (while running)


class NodeClosed(Handover):
    """:meth:`NodeProcess.close`'s answer: the hand-over and the node's stats."""

    node: NodeStats
    exit_code: NotRequired[int | None]  #: the node process's (the first close only)


class NodeProcess:
    """One ROS 2 node in its own process (module doc).

    ``config``: the node's config frame (its name, subscriptions); ``on_frame``: called on the
    reader thread with every frame the node sends but ``ready`` and ``stats``; ``eager``: each
    frame goes to the pipe at once (a latency path), else at :meth:`flush` or when
    ``flush_bytes`` are held (one system call per period, the session's tap). The
    constructor returns once the node is up (``ready``), or raises Ros2Error with its reason.
    """

    def __init__(self, config: NodeConfig, *, on_frame: Callable[[tuple[Any, ...]], None]
                 | None = None, domain_id: int | None = None,
                 start_timeout_s: float = 30.0, max_pending_bytes: int = 8 * 1024 * 1024,
                 flush_bytes: int = 64 * 1024, eager: bool = True) -> None:
        self.on_frame = on_frame
        self.eager = bool(eager)  # hand each frame over at once (else: at flush or when full)
        self.max_pending_bytes = int(max_pending_bytes)
        self.flush_bytes = int(flush_bytes)
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.info: NodeReady | None = None  #: the node's ready frame
        self.stats: NodeStats = {}
        self.error: str | None = None
        self.spent_s = 0.0  #: wall time the callers spent in send() and flush() [s]
        self._lock = threading.Lock()
        self._pending = bytearray()
        self._gone: str | None = None
        self._closed = False
        self._ready = threading.Event()
        self._matched: dict[str, int] | None = None
        self._matched_ev = threading.Event()
        self._proc = subprocess.Popen(  # noqa: S603 - a Python with rclpy, our module
            [ros2_python(), "-m", "host.ros2.node"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, env=node_environment(domain_id), close_fds=True)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._in = self._proc.stdin
        self._reader = threading.Thread(target=self._read, args=(self._proc.stdout,),
                                        name="ros2-node-reader", daemon=True)
        self._reader.start()
        try:
            self._in.write(frame(("config", dict(config))))
            self._in.flush()
        except OSError as exc:
            self._kill()
            raise Ros2Error(f"the ROS 2 node process did not take its config: {exc}") from exc
        if not self._ready.wait(start_timeout_s) or self.error:
            why = self.error or f"no answer within {start_timeout_s:g} s"
            self._kill()
            raise Ros2Error(f"the ROS 2 node did not start: {why}")
        self._fd = self._in.fileno()
        os.set_blocking(self._fd, False)  # from here on the caller never waits for the node

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    # -- the node's frames
    def _read(self, out: IO[bytes]) -> None:
        while True:
            try:
                call = read_frame(out)
            except Exception as exc:  # noqa: BLE001 - a corrupt frame ends the reading
                self.error = self.error or f"bad frame from the node: {exc}"
                call = None
            if call is None:
                if not self._ready.is_set():
                    self.error = self.error or (f"the node process ended (exit code "
                                                f"{self._proc.poll()})")
                self._ready.set()
                self._matched_ev.set()
                return
            op = call[0]
            if op == "ready":
                self.info = call[1]
                self._ready.set()
            elif op == "error":
                self.error = self.error or str(call[1])
                self._ready.set()
            elif op == "stats":
                self.stats = call[1]
            elif op == "matched":
                self._matched = dict(call[1])
                self._matched_ev.set()
            elif self.on_frame is not None:
                try:
                    self.on_frame(call)
                except Exception as exc:  # noqa: BLE001 - one bad sample must not stop reading
                    log.warning("ROS 2 node frame %s: handler failed: %s", op, exc)

    def matched(self, timeout_s: float = 2.0) -> dict[str, int]:
        """Subscribers matched per published topic, as the node sees them now."""
        self._matched_ev.clear()
        self.send(("matched",))
        self.flush()
        self._matched_ev.wait(timeout_s)
        return dict(self._matched or {})

    # -- the hand-over
    def send(self, call: tuple[object, ...]) -> bool:
        """Hand one frame over (never waits); False when it was dropped."""
        t0 = time.perf_counter()
        kind = str(call[0])
        data = frame(call)
        with self._lock:
            held = len(self._pending)
            if self._closed or self._gone is not None or \
                    held + len(data) > self.max_pending_bytes:
                self.dropped[kind] = self.dropped.get(kind, 0) + 1
                ok = False
            else:
                self._pending += data
                self.sent[kind] = self.sent.get(kind, 0) + 1
                ok = True
                if held + len(data) >= self.flush_bytes or (self.eager and held == 0):
                    self._drain()
        self.spent_s += time.perf_counter() - t0
        return ok

    def flush(self) -> None:
        """Hand over what the pipe takes now (never waits)."""
        t0 = time.perf_counter()
        with self._lock:
            if not self._closed:
                self._drain()
        self.spent_s += time.perf_counter() - t0

    def _drain(self) -> None:
        while self._pending and self._gone is None:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                return
            except OSError as exc:
                self._gone = f"the ROS 2 node process is gone ({type(exc).__name__}; exit " \
                             f"code {self._proc.poll()})"
                self.dropped["(bytes held when the node went)"] = len(self._pending)
                self._pending.clear()
                return
            del self._pending[:n]

    def handover(self) -> Handover:
        with self._lock:
            return {"sent": dict(self.sent), "dropped": dict(self.dropped),
                    "dropped_total": sum(self.dropped.values()),
                    "pending_bytes": len(self._pending), "node_gone": self._gone}

    # -- the end
    def close(self, timeout_s: float = 10.0) -> NodeClosed:
        """Hand over what is held (up to ``timeout_s``), end the node's input, wait for its
        stats and its exit (killed if it does not exit); returns the hand-over and the
        node's stats. Idempotent."""
        with self._lock:
            if self._closed:
                return {**self.handover_locked(), "node": self.stats}
            self._closed = True
            deadline = time.monotonic() + timeout_s
            while self._pending and self._gone is None and time.monotonic() < deadline:
                self._drain()
                if self._pending:
                    time.sleep(0.002)
            if self._pending:
                self.dropped["(bytes held at close)"] = len(self._pending)
                self._pending.clear()
        try:
            self._in.close()
        except OSError as exc:
            log.debug("ROS 2 node input close: %s", exc)
        try:
            self._proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("the ROS 2 node process did not exit: killed")
            self._kill()
        self._reader.join(2.0)
        with self._lock:
            return {**self.handover_locked(), "node": self.stats,
                    "exit_code": self._proc.returncode}

    def handover_locked(self) -> Handover:
        return {"sent": dict(self.sent), "dropped": dict(self.dropped),
                "dropped_total": sum(self.dropped.values()), "node_gone": self._gone}

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                if f is not None:
                    f.close()
            except OSError as exc:
                log.debug("ROS 2 node pipe close: %s", exc)

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
