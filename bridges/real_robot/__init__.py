"""The CAN-bus bridge (``fedrl[can]``): a base on a CAN bus, frames described by a DBC file.

``bridges.real_robot.sim_base`` is a stand-in base on any python-can bus (an ideal base in a
walled square) for trying the bridge, or a whole federated robot, without hardware.
"""

from bridges.real_robot.bridge import CanBridge, CanConfig, default_dbc

__all__ = ["CanBridge", "CanConfig", "default_dbc"]
