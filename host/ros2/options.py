"""The command-line options of ROS 2 (``run``, ``demo``, ``bench session``, ``ros2``):
``--ros2`` and ``--ros-domain-id`` (docs/ros2.md)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from pi_thimble.errors import ConfigError

from host.ros2.env import DOMAIN_ID_MAX
from host.ros2.tap import Ros2Options, Ros2Tap

__all__ = ["add_ros2_arguments", "add_domain_argument", "check_domain", "tap_factory"]


def add_domain_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ros-domain-id", type=int, default=None, metavar="ID",
                   help=f"ROS_DOMAIN_ID of the ROS 2 node, 0..{DOMAIN_ID_MAX} (default: the "
                   "environment's, else 0); discovery stays on this machine unless "
                   "ROS_AUTOMATIC_DISCOVERY_RANGE says otherwise (docs/ros2.md)")


def add_ros2_arguments(p: argparse.ArgumentParser) -> None:
    """``--ros2`` (publish the session on ROS 2) and ``--ros-domain-id``."""
    p.add_argument("--ros2", action="store_true",
                   help="publish the session on ROS 2 (joint states, poses, wrenches, the "
                   "thimbles' forces and platforms; a ROS 2 node in its own process; "
                   "docs/ros2.md)")
    add_domain_argument(p)


def check_domain(domain_id: int | None) -> None:
    if domain_id is not None and not 0 <= domain_id <= DOMAIN_ID_MAX:
        raise ConfigError("--ros-domain-id", domain_id, f"0..{DOMAIN_ID_MAX}")


def tap_factory(args: argparse.Namespace | None = None, *, domain_id: int | None = None,
                enabled: bool | None = None) -> Callable[[Any, Any], Any] | None:
    """The session hook that wraps the recorder in a :class:`Ros2Tap` (None without
    ``--ros2``)."""
    on = bool(getattr(args, "ros2", False)) if enabled is None else enabled
    if not on:
        return None
    dom = getattr(args, "ros_domain_id", None) if domain_id is None else domain_id
    check_domain(dom)

    def make(rec: Any, team: Any) -> Ros2Tap:
        n = int(getattr(team, "n_robots", 0) or 0)
        return Ros2Tap(rec, Ros2Options(domain_id=dom), n_robots=n)

    return make
