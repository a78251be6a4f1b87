"""The ROS 2 topics, their types, QoS and frames (docs/ros2.md has this table). Standard library
only: the node process and the tests read it.

Frames (REP 103 / REP 105): right-handed, x forward, z up, SI units (m, rad, s, N, N·m).
``world`` is the team's fixed frame (the table's, z up). ``thimble_<name>`` is a thimble's
platform frame: z from the platform into the finger pad, so a force pressing the finger is
+z. The operator's poses are in ``world`` too (the operator's workspace is mapped 1:1).

Stamps: every header stamp is wall-clock time (ROS time without a simulated clock): the
session's start plus the session time t, the same as the recording's log time, so a bag and
the MCAP recording of one session line up. The haptic device stamps with its own clock.

QoS: ``sensor`` = best effort, keep last 5, volatile (rclpy's qos_profile_sensor_data) for the
streams at 50–200 Hz; ``latched`` = reliable, transient local, keep last 1, for what changes
rarely (a thimble's mode). A subscriber that asks for reliable delivery gets nothing from a
best-effort publisher: subscribe to the sensor streams with best effort.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Topic", "session_topics", "haptic_topics", "operator_topics", "joint_names",
           "thimble_joint_names", "WORLD", "thimble_frame"]

WORLD = "world"


def thimble_frame(name: str) -> str:
    return f"thimble_{name}"


@dataclass(frozen=True)
class Topic:
    """One row of the topic table."""

    name: str
    type: str  # the ROS 2 type, package/msg/Name
    qos: str  # "sensor" | "latched"
    frame: str  # the header's frame_id ("" for a type without a header)
    rate: str  # how often
    what: str


def joint_names(n_robots: int) -> list[str]:
    """The team's joints as ``/joint_states`` names them: ``r<i>_joint<k>``, k = 1..7."""
    return [f"r{i}_joint{k}" for i in range(n_robots) for k in range(1, 8)]


def thimble_joint_names(name: str) -> list[str]:
    """A thimble platform's JointState names: α, β [rad], d [m], the three servo pulses [s]."""
    return [f"{name}_alpha", f"{name}_beta", f"{name}_d",
            f"{name}_servo1_pulse", f"{name}_servo2_pulse", f"{name}_servo3_pulse"]


def _thimble_rows(name: str) -> list[Topic]:
    fr = thimble_frame(name)
    return [
        Topic(f"/thimble/{name}/force", "geometry_msgs/msg/WrenchStamped", "sensor", fr,
              "100 Hz", "the fingertip force the FSR measures (force.z) [N]"),
        Topic(f"/thimble/{name}/force_target", "geometry_msgs/msg/WrenchStamped", "sensor", fr,
              "100 Hz", "the force the thimble is asked (the set point after the clip to "
              "force_max, along the commanded tilt) [N]"),
        Topic(f"/thimble/{name}/joint_states", "sensor_msgs/msg/JointState", "sensor", "",
              "100 Hz", "the platform: α, β [rad], d [m] and the three servo pulses [s]"),
        Topic(f"/thimble/{name}/mode", "std_msgs/msg/String", "latched", "",
              "on change", "ACTIVE, SAFE, FAULT, ... (the device's mode)"),
    ]


def session_topics(n_robots: int, thimbles: list[str], fingers: list[str]) -> list[Topic]:
    """What ``run|demo --ros2`` publishes for a team of ``n_robots`` and these thimbles."""
    rows = [
        Topic("/joint_states", "sensor_msgs/msg/JointState", "sensor", "", "100 Hz",
              "the team's joints r<i>_joint<k>: position [rad], velocity [rad/s], "
              "effort (commanded torque) [N m]"),
        Topic("/internal_force", "std_msgs/msg/Float64", "sensor", "", "100 Hz",
              "σ, the load-free squeeze the thimbles render [N]"),
        Topic("/object/pose", "geometry_msgs/msg/PoseStamped", "sensor", WORLD, "100 Hz",
              "the object's pose (simulation: its true pose)"),
    ]
    for i in range(n_robots):
        rows += [
            Topic(f"/r{i}/ee_pose", "geometry_msgs/msg/PoseStamped", "sensor", WORLD,
                  "100 Hz", f"arm {i}'s end-effector pose"),
            Topic(f"/r{i}/wrench", "geometry_msgs/msg/WrenchStamped", "sensor", WORLD,
                  "100 Hz", f"the wrench measured at arm {i}'s wrist, world axes, on the end "
                  "effector [N, N m]"),
        ]
    for name in thimbles:
        rows += _thimble_rows(name)
    rows += operator_topics("/operator", fingers)
    rows.append(Topic("/tf", "tf2_msgs/msg/TFMessage", "sensor", WORLD, "50 Hz",
                      "world → r<i>_ee, world → object (only where the node's Python has "
                      "tf2_msgs: not in the PyPI wheels)"))
    return rows


def operator_topics(namespace: str, fingers: list[str]) -> list[Topic]:
    """The operator's poses under ``namespace``: what ``ros2 haptic`` publishes and
    ``--operator ros2:NAMESPACE`` reads."""
    ns = namespace.rstrip("/")
    rows = [Topic(f"{ns}/hand", "geometry_msgs/msg/PoseStamped", "sensor", WORLD, "100 Hz",
                  "the operator's hand frame (optional for --operator ros2)")]
    rows += [Topic(f"{ns}/{f}/pose", "geometry_msgs/msg/PoseStamped", "sensor", WORLD,
                   "100 Hz", f"the operator's {f} fingertip (orientation unused)")
             for f in fingers]
    return rows


def haptic_topics(thimbles: list[str], fingers: list[str], wrench: str | None,
                  grasp: str | None) -> list[Topic]:
    """What ``thimble-host ros2 haptic`` subscribes to (first) and publishes."""
    rows = []
    if wrench:
        rows.append(Topic(wrench, "geometry_msgs/msg/WrenchStamped", "sensor", WORLD,
                          "the lab's", "subscribed: the wrench on the grasped object "
                          "(world axes), rendered on the fingertips"))
    if grasp:
        rows.append(Topic(grasp, "geometry_msgs/msg/WrenchStamped", "sensor", "",
                          "the lab's", "subscribed: the grasp's squeeze σ = force.z [N]"))
    for name in thimbles:
        rows += _thimble_rows(name)
    rows += operator_topics("/operator", fingers)
    return rows
