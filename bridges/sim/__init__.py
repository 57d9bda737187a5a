"""The PyBullet simulation bridge (``make_bridge("sim", ...)``; needs ``fedrl[sim]``).

Importing this package imports pybullet (its banner silenced); the registry imports it only when
the ``"sim"`` bridge is chosen. Layouts: :data:`LAYOUTS`; bases: :data:`ROBOTS`.
"""

from bridges.layouts import LAYOUTS, make_layout
from bridges.sim.bridge import ROBOTS, PyBulletBridge, RobotModel, SimConfig
from bridges.sim.quiet import quiet_fds

__all__ = [
    "LAYOUTS",
    "ROBOTS",
    "PyBulletBridge",
    "RobotModel",
    "SimConfig",
    "make_layout",
    "quiet_fds",
]
