"""The ROS 2 bridge: drive any base that takes ``geometry_msgs/Twist`` on ``cmd_vel`` and
reports ``nav_msgs/Odometry`` on ``odom`` (optionally ``sensor_msgs/LaserScan`` for ranges and a
``std_msgs/Bool`` contact topic for collisions).

Steps run in real time over the newest odometry (:mod:`bridges.realtime`); a real robot cannot
teleport, so ``reset`` raises :class:`~bridges.ResetNotSupportedError`.

The bridge owns an rclpy context of its own (several bridges, or a bridge inside a program that
uses rclpy itself, do not share global state) and spins it in a daemon thread. Subscriptions
are best-effort, which matches both best-effort and reliable publishers. Set
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` when the robot's nodes run on the same machine.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

from bridges.base import BridgeError, RobotState
from bridges.geometry import ray_angles, wrap_angle
from bridges.options import build_options, require, require_positive
from bridges.realtime import RealtimeBridge, RealtimeConfig

try:
    import rclpy
    import rclpy.context
    import rclpy.executors
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Bool
except ImportError as exc:  # the registry turns this into "install fedrl[ros2]"
    raise ModuleNotFoundError(
        f"the ros2 bridge needs rclpy and the ROS 2 message packages: {exc}", name="rclpy"
    ) from exc


@dataclass(frozen=True, kw_only=True)
class Ros2Config(RealtimeConfig):
    """Options of the ``"ros2"`` bridge (the ``[bridge]`` section with ``type = "ros2"``)."""

    namespace: str = ""
    """Namespace of the robot's topics (for example ``"/robot1"``); empty: none."""
    cmd_vel_topic: str = "cmd_vel"
    """``geometry_msgs/Twist`` commands go here (relative names are under ``namespace``)."""
    odom_topic: str = "odom"
    """``nav_msgs/Odometry`` from the base: pose in the odometry frame and body-frame twist."""
    scan_topic: str = ""
    """``sensor_msgs/LaserScan`` to read ``rays`` ranges from; empty: no range sensing."""
    contact_topic: str = ""
    """``std_msgs/Bool``, true while the base touches something (a bumper); empty: the bridge
    never reports a collision (the task then ends episodes by target or time only)."""
    estop_topic: str = ""
    """``std_msgs/Bool``, true while the emergency stop is engaged: the base gets zero, the
    running episode is interrupted and the next one waits until it is false again; empty:
    no emergency-stop input (the base's own e-stop still works, unseen by the bridge)."""
    node_name: str = "fedrl_bridge"
    """Name of the bridge's node."""
    rays: int = 0
    """Range readings taken from the scan, spread over ``ray_fov`` (needs ``scan_topic``)."""
    ray_fov: float = 2 * math.pi
    """Angular spread of the readings, radians, centred straight ahead."""
    ray_length: float = 2.0
    """Distances beyond this (or missing / invalid readings) are reported as this, metres."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_positive("ray_length", self.ray_length)
        require(self.rays >= 0, "rays", "must be >= 0", self.rays)
        require(0 < self.ray_fov <= 2 * math.pi, "ray_fov", "must be in (0, 2 pi]", self.ray_fov)
        require(
            self.rays == 0 or bool(self.scan_topic),
            "rays",
            "needs scan_topic (the LaserScan to read them from)",
            self.rays,
        )
        require(bool(self.cmd_vel_topic), "cmd_vel_topic", "must not be empty", self.cmd_vel_topic)
        require(bool(self.odom_topic), "odom_topic", "must not be empty", self.odom_topic)


def scan_ranges(scan: Any, angles: tuple[float, ...], limit: float) -> tuple[float, ...]:
    """Readings of ``scan`` (a LaserScan) nearest to each of ``angles``, capped at ``limit``.

    A direction outside the scan's field of view, or an invalid reading (NaN, inf, outside
    ``range_min``..``range_max``), reports ``limit``: nothing seen."""
    out = []
    count = len(scan.ranges)
    for angle in angles:
        value = limit
        if count and scan.angle_increment != 0:
            offset = wrap_angle(angle - scan.angle_min) % (2 * math.pi)
            index = round(offset / scan.angle_increment)
            if 0 <= index < count:
                r = float(scan.ranges[index])
                if math.isfinite(r) and scan.range_min <= r <= scan.range_max:
                    value = min(r, limit)
        out.append(value)
    return tuple(out)


def yaw_of(q: Any) -> float:
    """Heading of a quaternion (rotation about z; roll and pitch ignored)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class Ros2Bridge(RealtimeBridge):
    """A real (or simulated) base behind ROS 2 topics. Options: :class:`Ros2Config`."""

    name = "ros2"

    def __init__(self, **options: Any) -> None:
        config = build_options(Ros2Config, options, owner="bridge 'ros2'")
        super().__init__(config)
        self.config = config
        self._angles = ray_angles(config.rays, config.ray_fov)
        self._scan: Any = None
        self._scan_received = -math.inf
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        try:
            self._node = rclpy.create_node(
                config.node_name, namespace=config.namespace or None, context=self._context
            )
            sensor_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
            self._pub = self._node.create_publisher(Twist, config.cmd_vel_topic, 10)
            self._node.create_subscription(
                Odometry, config.odom_topic, self._odometry_arrived, sensor_qos
            )
            if config.scan_topic:
                self._node.create_subscription(
                    LaserScan, config.scan_topic, self._on_scan, sensor_qos
                )
            if config.contact_topic:
                self._node.create_subscription(
                    Bool, config.contact_topic, self._on_contact, sensor_qos
                )
            if config.estop_topic:
                self._node.create_subscription(Bool, config.estop_topic, self._on_estop, sensor_qos)
            self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._node)
            self._spinner = threading.Thread(
                target=self._spin, name=f"ros2-bridge-{config.node_name}", daemon=True
            )
            self._spinner.start()
            self._start_stream()
        except BaseException:
            self._context.try_shutdown()
            raise

    @property
    def range_angles(self) -> tuple[float, ...]:
        return self._angles

    @property
    def range_max(self) -> float:
        return self.config.ray_length if self._angles else math.inf

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # the context was shut down under the executor: that is close()
            if self._context.ok():
                raise

    def _on_contact(self, msg: Any) -> None:
        self._note_contact(bool(msg.data))

    def _on_estop(self, msg: Any) -> None:
        self._note_estop(bool(msg.data))

    def _on_scan(self, msg: Any) -> None:
        with self._cond:
            self._scan, self._scan_received = msg, self._now()
            self._cond.notify_all()

    def _stale_sensors(self, now: float) -> str | None:
        if not self._angles or now - self._scan_received <= self.config.odom_timeout:
            return None
        return (
            f"no scan on {self._topic(self.config.scan_topic)!r} for {self.config.odom_timeout} s"
        )

    # -- RealtimeBridge hooks --------------------------------------------------------------------

    def _send(self, linear: float, angular: float) -> None:
        if not self._context.ok():
            raise BridgeError("the ROS 2 context was shut down")
        msg = Twist()
        msg.linear.x = float(linear)
        msg.angular.z = float(angular)
        self._pub.publish(msg)

    def _topic(self, name: str) -> str:
        """The full name of a topic (relative names are under the namespace)."""
        if not name.startswith("/") and self.config.namespace:
            return f"{self.config.namespace.rstrip('/')}/{name}"
        return name

    def _source(self) -> tuple[str, str]:
        return (
            f"on {self._topic(self.config.odom_topic)!r}",
            "is the robot running, on this ROS domain?",
        )

    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        pose, twist = sample.pose.pose, sample.twist.twist
        ranges = None
        if self._angles:
            scan = self._scan
            ranges = (
                scan_ranges(scan, self._angles, self.config.ray_length)
                if scan is not None
                else tuple(self.config.ray_length for _ in self._angles)
            )
        stamp = sample.header.stamp
        return RobotState(
            x=float(pose.position.x),
            y=float(pose.position.y),
            yaw=wrap_angle(yaw_of(pose.orientation)),
            linear=float(twist.linear.x),
            angular=float(twist.angular.z),
            collided=collided,
            ranges=ranges,
            stamp=float(stamp.sec) + 1e-9 * float(stamp.nanosec),
        )

    def _shutdown(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._spinner.join(timeout=2.0)
