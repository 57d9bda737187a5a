"""A stand-in ROS 2 robot: an ideal differential-drive base in a walled square arena.

    python -m bridges.ros2.sim_base [--namespace /robot1] [--rate 50] [--arena-size 4]

It subscribes to ``cmd_vel`` (``geometry_msgs/Twist``), integrates the unicycle model at
``--rate`` Hz and publishes ``odom`` (``nav_msgs/Odometry``), ``scan`` (``sensor_msgs/LaserScan``,
distances to the arena walls) and ``contact`` (``std_msgs/Bool``, true while the base touches
a wall, where it stops). A command older than ``--cmd-timeout`` seconds stops the base, as
real bases do. It lets the ``ros2`` bridge, and a whole federated robot, run over real DDS
without a robot; the test suite uses it the same way. Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

import rclpy
import rclpy.context
import rclpy.executors
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Bool

from bridges.kinematics import BaseState, advance, ray_distance
from bridges.layouts import make_layout
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser


class SimBase:
    """The node; :meth:`start` spins it in a thread, :meth:`stop` ends it."""

    def __init__(
        self,
        *,
        namespace: str = "",
        rate: float = 50.0,
        arena_size: float = 4.0,
        layout: str = "empty",
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        radius: float = 0.2,
        beams: int = 360,
        scan_range: float = 6.0,
        cmd_timeout: float = 0.5,
    ) -> None:
        self.rate, self.radius = rate, radius
        self.arena = make_layout(layout, size=arena_size)
        self.beams, self.scan_range, self.cmd_timeout = beams, scan_range, cmd_timeout
        self.state = BaseState(*start)
        self._cmd = (0.0, 0.0)
        self._cmd_time = -math.inf
        self._lock = threading.Lock()
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node(
            "sim_base", namespace=namespace or None, context=self._context
        )
        self._odom = self.node.create_publisher(Odometry, "odom", 10)
        self._scan = self.node.create_publisher(LaserScan, "scan", 10)
        self._contact = self.node.create_publisher(Bool, "contact", 10)
        self.node.create_subscription(Twist, "cmd_vel", self._on_cmd, 10)
        self.node.create_timer(1.0 / rate, self._tick)
        self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="sim-base", daemon=True)
        self._last = time.monotonic()

    def start(self) -> SimBase:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self._context.try_shutdown()
        self._thread.join(timeout=2.0)

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:
            if self._context.ok():
                raise

    def _on_cmd(self, msg: Any) -> None:
        with self._lock:
            self._cmd = (float(msg.linear.x), float(msg.angular.z))
            self._cmd_time = time.monotonic()

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        with self._lock:
            fresh = self.cmd_timeout <= 0 or now - self._cmd_time <= self.cmd_timeout
            linear, angular = self._cmd if fresh else (0.0, 0.0)
            self.state = advance(self.state, linear, angular, dt, self.arena, self.radius)
            st = self.state
        stamp = self.node.get_clock().now().to_msg()
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = "odom"
        odom.child_frame_id = "base_link"
        odom.pose.pose.position.x = st.x
        odom.pose.pose.position.y = st.y
        odom.pose.pose.orientation.z = math.sin(st.yaw / 2)
        odom.pose.pose.orientation.w = math.cos(st.yaw / 2)
        odom.twist.twist.linear.x = st.linear
        odom.twist.twist.angular.z = st.angular
        self._odom.publish(odom)
        self._contact.publish(Bool(data=st.touching))
        if self.beams:
            scan = LaserScan()
            scan.header.stamp = stamp
            scan.header.frame_id = "base_link"
            scan.angle_min = -math.pi
            scan.angle_increment = 2 * math.pi / self.beams
            scan.angle_max = scan.angle_min + scan.angle_increment * (self.beams - 1)
            scan.range_min = 0.0
            scan.range_max = self.scan_range
            scan.ranges = [
                min(
                    self.scan_range,
                    ray_distance(
                        self.arena, st.x, st.y, st.yaw + scan.angle_min + i * scan.angle_increment
                    ),
                )
                for i in range(self.beams)
            ]
            self._scan.publish(scan)


def main(argv: list[str] | None = None) -> int:
    p = standin_parser("python -m bridges.ros2.sim_base", __doc__.splitlines()[0])
    p.add_argument("--namespace", default="", help="namespace of the topics (e.g. /robot1)")
    p.add_argument("--beams", type=int, default=360, help="LaserScan beams (0: no scan)")
    args = p.parse_args(argv)
    check_standin_args(p, args)
    if args.beams < 0:
        p.error("--beams must be >= 0")
    base = SimBase(
        namespace=args.namespace,
        rate=args.rate,
        arena_size=args.arena_size,
        radius=args.radius,
        beams=args.beams,
        cmd_timeout=args.cmd_timeout,
        layout=args.layout,
        start=args.start,
    ).start()
    banner = f"sim_base: serving {base.node.get_namespace()} at {args.rate:g} Hz"
    return serve_until_signalled(banner, base.stop)


if __name__ == "__main__":
    sys.exit(main())
