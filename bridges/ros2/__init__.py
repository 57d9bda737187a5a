"""The ROS 2 bridge (``fedrl[ros2]``): any base with ``cmd_vel`` / ``odom`` topics.

``bridges.ros2.sim_base`` is a stand-in robot (an ideal base in a walled square, or the
PyBullet arena) for trying the bridge, or a whole federated robot, over real DDS without
hardware.
"""

from bridges.ros2.bridge import Ros2Bridge
from bridges.ros2.config import Ros2Config

__all__ = ["Ros2Bridge", "Ros2Config"]
