"""Options of the ``"ros2"`` bridge and the QoS settings of its topics (no rclpy needed).

A topic's QoS is a short string in the ``[bridge]`` section: a preset, or comma-separated
settings on top of the default (``reliable``, ``volatile``, depth 10), for example
``odom_qos = "sensor_data"`` or ``estop_qos = "reliable,transient_local,1"``:

==================  ================================================================
``sensor_data``     best effort, volatile, depth 5 (rclpy's sensor-data profile)
``default``         reliable, volatile, depth 10 (rclpy's default for publishers)
``reliable``        reliability (with any other setting)
``best_effort``     reliability
``volatile``        durability
``transient_local`` durability (a late subscriber gets the last message)
an integer          history depth (keep last N)
==================  ================================================================

A best-effort subscription matches every publisher; a reliable one only reliable publishers;
a transient-local subscription only transient-local publishers. The bridge logs a warning
naming the option to change when a peer's QoS is incompatible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridges.options import require, require_choice, require_positive
from bridges.realtime import RealtimeConfig

CMD_VEL_TYPES = ("twist", "twist_stamped")


@dataclass(frozen=True, kw_only=True, slots=True)
class QosSpec:
    """A topic's QoS, as parsed from its option string."""

    reliable: bool = True
    transient_local: bool = False
    depth: int = 10

    def __str__(self) -> str:
        return ",".join(
            (
                "reliable" if self.reliable else "best_effort",
                "transient_local" if self.transient_local else "volatile",
                str(self.depth),
            )
        )


_PRESETS = {
    "sensor_data": QosSpec(reliable=False, depth=5),
    "default": QosSpec(),
}


def parse_qos(key: str, text: str) -> QosSpec:
    """The :class:`QosSpec` an option string describes; ``ValueError`` naming ``key`` if not."""
    reliable, transient, depth = True, False, 10
    for raw in text.split(","):
        token = raw.strip().lower()
        if token in _PRESETS:
            preset = _PRESETS[token]
            reliable, transient, depth = preset.reliable, preset.transient_local, preset.depth
        elif token in ("reliable", "best_effort"):
            reliable = token == "reliable"
        elif token in ("volatile", "transient_local"):
            transient = token == "transient_local"
        elif token.isdigit() and int(token) >= 1:
            depth = int(token)
        else:
            raise ValueError(
                f"{key}: unknown QoS setting {raw.strip()!r} in {text!r} (use sensor_data, "
                "default, reliable, best_effort, volatile, transient_local or a depth >= 1)"
            )
    return QosSpec(reliable=reliable, transient_local=transient, depth=depth)


QOS_KEYS = (
    "cmd_vel_qos", "odom_qos", "scan_qos", "contact_qos", "estop_qos", "status_qos", "pose_qos",
)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class Ros2Config(RealtimeConfig):
    """Options of the ``"ros2"`` bridge (the ``[bridge]`` section with ``type = "ros2"``).

    Every option is also a read-only parameter of the bridge's node, so
    ``--ros-args -p max_linear:=0.8`` overrides the file as in any ROS 2 node."""

    namespace: str = ""
    """Namespace of the robot's topics (for example ``"/robot1"``); empty: none. A
    ``--ros-args -r __ns:=/robot2`` remap wins."""
    node_name: str = "fedrl_bridge"
    """Name of the bridge's node (``-r __node:=...`` wins)."""
    cmd_vel_topic: str = "cmd_vel"
    """Velocity commands go here (relative names are under ``namespace``)."""
    cmd_vel_type: str = "twist"
    """``twist`` (``geometry_msgs/Twist``) or ``twist_stamped`` (``geometry_msgs/TwistStamped``,
    what ros2_control's diff_drive_controller and several vendors' Jazzy robots take)."""
    frame_id: str = "base_link"
    """``header.frame_id`` of stamped commands."""
    odom_topic: str = "odom"
    """``nav_msgs/Odometry`` from the base: pose in the odometry frame and body-frame twist."""
    pose_topic: str = ""
    """``geometry_msgs/PoseWithCovarianceStamped`` from a localisation system (AMCL's
    ``amcl_pose``, a SLAM node's pose) in the map frame: the bridge then reports poses in that
    frame, moving the latest one with odometry between its messages (what the map -> odom
    transform does), so odometry's drift does not misplace the robot in a known site
    (``layout`` is then in the map frame). Empty: poses are odometry's."""
    scan_topic: str = ""
    """``sensor_msgs/LaserScan`` to read ``rays`` ranges from; empty: no range sensing."""
    scan_x: float = 0.0
    """Where the laser is mounted: x of its frame in the base frame, metres (forward)."""
    scan_y: float = 0.0
    """y of the laser frame in the base frame, metres (left)."""
    scan_yaw: float = 0.0
    """Yaw of the laser frame in the base frame, radians (tf2 is not available from the
    Python wheels, so the mounting is given here and applied to every reading)."""
    contact_topic: str = ""
    """``std_msgs/Bool``, true while the base touches something (a bumper); empty: the bridge
    never reports a collision (the task then ends episodes by target or time only)."""
    estop_topic: str = ""
    """``std_msgs/Bool``, true while the emergency stop is engaged: the base gets zero, the
    running episode is interrupted and the next one waits until it is false again; empty:
    no emergency-stop input (the base's own e-stop still works, unseen by the bridge)."""
    estop_timeout: float = 0.0
    """Seconds without a message on ``estop_topic`` after which the e-stop counts as engaged
    until a message says false again: for an e-stop that sends its state periodically (a
    wireless one), whose silence means its radio, node or publisher is gone. 0: off (an
    e-stop that publishes on change only)."""
    status_topic: str = "/diagnostics"
    """``diagnostic_msgs/DiagnosticArray`` for operators: the bridge's state and the robot's
    federation state (run, round, model version, episode, recent success); empty: none."""
    status_period: float = 1.0
    """Seconds between status messages (one is also sent on every change, in order: while a
    change waits for a status listener that blocks, the periodic message is skipped, as it
    would overtake the change)."""
    cmd_vel_qos: str = "default"
    """QoS of the command publisher (reliable, as drivers expect)."""
    odom_qos: str = "sensor_data"
    """QoS of the odometry subscription (best effort matches every publisher)."""
    scan_qos: str = "sensor_data"
    """QoS of the scan subscription."""
    contact_qos: str = "sensor_data"
    """QoS of the bumper subscription."""
    estop_qos: str = "sensor_data"
    """QoS of the e-stop subscription (best effort: it must never fail to match)."""
    status_qos: str = "default"
    """QoS of the status publisher."""
    pose_qos: str = "sensor_data"
    """QoS of the localisation subscription (AMCL publishes reliable, transient local: a
    best-effort subscription matches it)."""
    use_sim_time: bool = False
    """Follow the simulator's clock on ``clock_topic``: the control period, the command rate,
    the timeouts and the stamps are then simulated seconds, so a simulator running faster
    than real time trains at its speed. A clock silent for more than ``max(1, odom_timeout)``
    wall-clock seconds stops the base like lost odometry."""
    clock_topic: str = "/clock"
    """``rosgraph_msgs/Clock`` with ``use_sim_time``."""
    rays: int = 0
    """Range readings taken from the scan, spread over ``ray_fov`` (needs ``scan_topic``)."""
    ray_fov: float = 2 * math.pi
    """Angular spread of the readings, radians, centred straight ahead."""
    ray_length: float = 2.0
    """Distances beyond this (or missing / invalid readings) are reported as this, metres."""
    ros_args: tuple[str, ...] = ()
    """ROS arguments for the bridge's context (what follows ``--ros-args`` on the
    ``fedclient`` command line: remaps ``-r``, parameters ``-p``, ``--params-file``)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_positive("ray_length", self.ray_length)
        require_positive("status_period", self.status_period)
        require(self.rays >= 0, "rays", "must be >= 0", self.rays)
        require(
            math.isfinite(self.estop_timeout) and self.estop_timeout >= 0,
            "estop_timeout",
            "must be a number of seconds >= 0 (0: off)",
            self.estop_timeout,
        )
        require(
            self.estop_timeout == 0 or bool(self.estop_topic),
            "estop_timeout",
            "needs estop_topic (the e-stop whose messages it expects)",
            self.estop_timeout,
        )
        require(0 < self.ray_fov <= 2 * math.pi, "ray_fov", "must be in (0, 2 pi]", self.ray_fov)
        require(
            self.rays == 0 or bool(self.scan_topic),
            "rays",
            "needs scan_topic (the LaserScan to read them from)",
            self.rays,
        )
        for key in ("scan_x", "scan_y", "scan_yaw"):
            require(math.isfinite(getattr(self, key)), key, "must be finite", getattr(self, key))
        for key in ("cmd_vel_topic", "odom_topic", "node_name", "clock_topic"):
            require(bool(getattr(self, key)), key, "must not be empty", getattr(self, key))
        require_choice("cmd_vel_type", self.cmd_vel_type, CMD_VEL_TYPES)
        for key in QOS_KEYS:
            parse_qos(key, getattr(self, key))

    def qos(self, key: str) -> QosSpec:
        """The parsed QoS of option ``key`` (one of :data:`QOS_KEYS`)."""
        return parse_qos(key, getattr(self, key))
