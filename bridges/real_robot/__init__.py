"""The CAN-bus bridge (``fedrl[can]``): a base on a CAN bus, driven through a profile of the
base: ``dbc`` (frames described by a DBC file, the default), ``agilex`` (AgileX UGV protocol
v2) or ``cia402`` (two CiA 402 motor drives over CANopen).

Stand-in bases for trying the bridge, or a whole federated robot, without hardware, on any
python-can bus: ``bridges.real_robot.sim_base`` (dbc), ``bridges.real_robot.sim_agilex`` and
``bridges.real_robot.sim_cia402``.
"""

from bridges.real_robot.bridge import CanBridge, CanConfig, parse_options
from bridges.real_robot.dbc import default_dbc

__all__ = ["CanBridge", "CanConfig", "default_dbc", "parse_options"]
