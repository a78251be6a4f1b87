"""ROS 2 for the session and the thimbles (docs/ros2.md).

The session never talks to ROS 2 itself: a ROS 2 node runs in its own process (``python -m
host.ros2.node`` with a Python that has rclpy: the project's own with the ``ros2`` extra, or
the venv ``make ros2-env`` builds), fed through a pipe that never blocks the caller.

- :mod:`host.ros2.tap`: ``run|demo --ros2``: the recorded channels forwarded to the node,
  which publishes them with ROS conventions;
- :mod:`host.ros2.haptic`: ``thimble-host ros2 haptic``: the thimbles as a ROS 2 haptic
  device (a lab's wrench or grasp force rendered on them);
- :mod:`host.ros2.operator`: ``--operator ros2:NAMESPACE``: hand and finger poses from ROS 2;
- :mod:`host.ros2.bench`: ``thimble-host ros2 bench``: wrench on ROS 2 → thimble set point.

:mod:`host.ros2.node`, :mod:`host.ros2.wire` and :mod:`host.ros2.topics` import nothing of the
project but each other (the node runs under the ROS 2 venv's Python).
"""
