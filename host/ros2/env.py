"""Where the ROS 2 node runs: its Python, its environment (docs/ros2.md).

The node's Python is, in this order: ``$THIMBLE_ROS2_PYTHON``; this interpreter when it has
rclpy (``pip install thimble-host[ros2]``); the ``.venv-ros2`` venv of a checkout
(``make ros2-env``). Discovery stays on this machine unless asked otherwise: when
``ROS_AUTOMATIC_DISCOVERY_RANGE`` is not set, the node gets ``LOCALHOST`` (set it to
``SUBNET`` to reach a lab's robot), as the project's Zenoh sessions keep multicast scouting
off; ``RMW_IMPLEMENTATION`` defaults to ``rmw_fastrtps_cpp`` (the PyPI wheels' RMW).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Mapping
from pathlib import Path

from pi_thimble.errors import ConfigError

from host.errors import HostError

__all__ = ["Ros2Error", "ros2_python", "node_environment", "project_root", "DOMAIN_ID_MAX"]

DOMAIN_ID_MAX = 101  #: the largest ROS_DOMAIN_ID whose ports are safe on Linux (ROS 2 docs)


class Ros2Error(HostError, RuntimeError):
    """A ROS 2 node that cannot start or run (the message says why; the commands exit 1)."""


def project_root() -> Path:
    """The folder that holds the ``host`` package (put on the node's PYTHONPATH)."""
    return Path(__file__).resolve().parents[2]


def ros2_python(env: Mapping[str, str] | None = None) -> str:
    """The Python the node runs with (module doc); Ros2Error says how to get one."""
    env = os.environ if env is None else env
    chosen = env.get("THIMBLE_ROS2_PYTHON")
    if chosen:
        if not Path(chosen).is_file():
            raise Ros2Error(f"THIMBLE_ROS2_PYTHON={chosen!r}: no such file (a Python with "
                            "rclpy, e.g. .venv-ros2/bin/python)")
        return chosen
    if importlib.util.find_spec("rclpy") is not None:
        return sys.executable
    venv = project_root() / ".venv-ros2" / "bin" / "python"
    if venv.is_file():
        return str(venv)
    raise Ros2Error("no Python with rclpy for the ROS 2 node: run `make ros2-env` in the "
                    "checkout (builds .venv-ros2 from requirements-ros2.lock), or `pip install "
                    "thimble-host[ros2]`, or set THIMBLE_ROS2_PYTHON to a Python that has rclpy")


def node_environment(domain_id: int | None = None,
                     base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The node process's environment (module doc); ``domain_id`` sets ROS_DOMAIN_ID."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if domain_id is not None:
        if not 0 <= int(domain_id) <= DOMAIN_ID_MAX:
            raise ConfigError("--ros-domain-id", domain_id, f"0..{DOMAIN_ID_MAX}")
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    root = str(project_root())
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env
