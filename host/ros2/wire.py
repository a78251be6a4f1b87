"""Frames between the host and its ROS 2 node process: a little-endian u32 length, then a
pickled tuple whose first item names it (docs/ros2.md). Standard library only: the node's side
runs under the ROS 2 venv's Python."""

from __future__ import annotations

import pickle
import struct
from typing import IO, Any, NotRequired, TypedDict

__all__ = ["HEADER", "MAX_FRAME", "NodeConfig", "NodeReady", "NodeStats", "Subscription", "frame",
           "read_frame"]

HEADER = struct.Struct("<I")
MAX_FRAME = 16 * 1024 * 1024  #: a longer frame is refused as corrupt [B]


class Subscription(TypedDict):
    """One subscription of the node: ``kind`` wrench, grasp or pose (a pose's frames carry
    ``key``)."""

    kind: str
    topic: str
    key: NotRequired[str]


class NodeConfig(TypedDict, total=False):
    """The node's config frame, ``("config", NodeConfig)``: every key has a default."""

    node: str  #: the node's name
    n_robots: int  #: the team's arms (the joint names), known before the first frame
    tf_hz: float  #: /tf at most this often
    nice: int  #: the node's niceness above its parent's
    subscribe: list[Subscription]


class NodeReady(TypedDict):
    """The node's answer to its config, ``("ready", NodeReady)``."""

    rmw: str  #: RMW_IMPLEMENTATION
    scheduling: str  #: "inherited" or "nice +n"
    tf: bool  #: tf2_msgs was there: /tf is published
    domain: str  #: ROS_DOMAIN_ID
    discovery: str  #: ROS_AUTOMATIC_DISCOVERY_RANGE


class NodeStats(TypedDict, total=False):
    """The node's last frame, ``("stats", NodeStats)`` (empty until it came)."""

    published: dict[str, int]  #: messages per topic
    received: dict[str, int]  #: messages per subscription
    errors: int  #: frames the node could not publish
    first_error: str
    matched: dict[str, int]  #: subscribers per published topic


def frame(call: tuple[object, ...]) -> bytes:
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
