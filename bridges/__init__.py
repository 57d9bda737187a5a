"""The robot interface: one small abstract mobile base that every bridge implements.

* :class:`RobotBridge` — send a velocity command, advance one control period, read the
  :class:`RobotState`; reset where the platform can; close (twice is fine; a context manager).
* :func:`make_bridge` — build a bridge by name from configuration
  (``make_bridge(section["type"], **other_keys)``); :func:`available_bridges` lists the installed
  ones. Built-in names: ``"sim"`` (PyBullet, ``fedrl[sim]``), ``"ros2"`` (any base with
  ``cmd_vel`` / ``odom`` topics, ``fedrl[ros2]``) and ``"can"`` (a base on a CAN bus: frames from
  a DBC file, an AgileX base or two CiA 402 drives, ``fedrl[can]``). Other packages add bridges
  through the ``fedrl.bridges`` entry-point group.
* :class:`Arena`, :class:`Box`, :class:`Pose2D` — the planar world a bridge may describe, so a
  task can place targets and spawn the robot in free space.

Importing this package imports no backend: pybullet, rclpy and python-can stay optional.
"""

from bridges.base import (
    BridgeClosedError,
    BridgeError,
    BridgeStatus,
    BridgeTimeoutError,
    BridgeUnavailableError,
    EmergencyStopError,
    EpisodeInterrupted,
    FeedbackInvalidError,
    FeedbackLostError,
    GeofenceError,
    RecoveryError,
    ResetNotSupportedError,
    RobotBridge,
    RobotState,
)
from bridges.geometry import Arena, Box, Pose2D, wrap_angle
from bridges.registry import (
    ENTRY_POINT_GROUP,
    available_bridges,
    bridge_class,
    make_bridge,
    registered_bridges,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "Arena",
    "Box",
    "BridgeClosedError",
    "BridgeError",
    "BridgeStatus",
    "BridgeTimeoutError",
    "BridgeUnavailableError",
    "EmergencyStopError",
    "EpisodeInterrupted",
    "FeedbackInvalidError",
    "FeedbackLostError",
    "GeofenceError",
    "Pose2D",
    "RecoveryError",
    "ResetNotSupportedError",
    "RobotBridge",
    "RobotState",
    "available_bridges",
    "bridge_class",
    "make_bridge",
    "registered_bridges",
    "wrap_angle",
]
