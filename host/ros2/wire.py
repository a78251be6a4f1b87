"""Frames between the host and its ROS 2 node process: a little-endian u32 length, then a
pickled tuple whose first item names it (docs/ros2.md). Standard library only: the node's side
runs under the ROS 2 venv's Python."""

from __future__ import annotations

import pickle
import struct
from typing import IO, Any

__all__ = ["HEADER", "MAX_FRAME", "frame", "read_frame"]

HEADER = struct.Struct("<I")
MAX_FRAME = 16 * 1024 * 1024  #: a longer frame is refused as corrupt [B]


def frame(call: tuple[Any, ...]) -> bytes:
    """One frame: the length, then the pickled tuple."""
    data = pickle.dumps(call, protocol=pickle.HIGHEST_PROTOCOL)
    return HEADER.pack(len(data)) + data


def read_frame(inp: IO[bytes]) -> tuple[Any, ...] | None:
    """The next frame's tuple from a blocking stream; None when the stream ended (or a frame
    was cut short, or longer than :data:`MAX_FRAME`)."""
    head = inp.read(HEADER.size)
    if len(head) < HEADER.size:
        return None
    (n,) = HEADER.unpack(head)
    if n > MAX_FRAME:
        return None
    data = inp.read(n)
    if len(data) < n:
        return None
    call = pickle.loads(data)  # noqa: S301 - frames from the process at the pipe's other end
    return call if isinstance(call, tuple) and call else None
