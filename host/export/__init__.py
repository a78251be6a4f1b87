"""Session recordings into other formats (``thimble-host export``, docs/export.md):

- :mod:`host.export.rosbag2`: a rosbag2 bag (MCAP storage, CDR, standard ROS 2 message
  types), the topics of the live ROS 2 bridge (host.ros2.topics) plus ``/tf``;
- :mod:`host.export.lerobot`: a LeRobot v3.0 dataset (one episode per recording, at a fixed
  rate, named float32 features).

:mod:`host.export.common` reads and checks the recording and writes the output beside its
place, moving it there only once it is whole.
"""
