"""A stand-in ROS 2 robot: an ideal base in a walled arena, or the PyBullet arena itself.

    python -m bridges.ros2.sim_base [--namespace /robot1] [--layout default]
    python -m bridges.ros2.sim_base --world pybullet --layout maze --rays 16 --clock \\
        --latency 0.08 --accel 1.5 --odom-noise 0.02

It subscribes to ``cmd_vel`` (``geometry_msgs/Twist``, or ``TwistStamped`` with
``--cmd-vel-type twist_stamped``) and publishes ``odom`` (``nav_msgs/Odometry``), ``scan``
(``sensor_msgs/LaserScan``) and ``contact`` (``std_msgs/Bool``, true while the base touches a
wall or an obstacle), one tick at a time. A command older than ``--cmd-timeout`` stops the base,
as real bases do (0 switches that off). ``--latency``, ``--accel`` / ``--angular-accel`` and
``--odom-noise`` / ``--odom-drift`` add a real base's imperfections
(:class:`bridges.imperfections.Imperfections`). With ``--operator SECONDS`` it also plays a site
operator: a driver that cannot get its base clear and asks for one (``operator_needed`` in its
diagnostics) has the base carried to a free place that many seconds later.

**Time.** Without ``--clock`` the robot runs in real time. With ``--clock`` it publishes its
simulated time on ``--clock-topic`` (``/clock``) and runs in lockstep with whoever drives it:
each command lets it simulate ``--lease`` seconds ahead as fast as it can (a 20 Hz command
interval by default), and with no command in force it keeps real-time pace (with
``--strict`` it waits instead, re-publishing its state, so that what it simulates never
depends on the machine's load). A command
stamped on this clock (``TwistStamped``) counts from its stamp, so the world never runs ahead
of its driver: a bridge's 0.2 s period is exactly 0.2 simulated seconds. A bridge with
``use_sim_time`` re-sends its command at a fixed simulated rate, so the robot simulates as fast
as the bridge keeps up. Each tick's sensor messages go out before its clock message.
Several robots run as several processes, each with its own namespace and clock topic.

It lets the ``ros2`` bridge, and a whole federated robot, run over real DDS without a robot;
the test suite uses it the same way. Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

import numpy as np
import rclpy
import rclpy.context
import rclpy.executors
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Bool

from bridges.imperfections import Imperfections
from bridges.ros2.worlds import KinematicWorld, PyBulletWorld, Sensed, World
from bridges.standin import check_standin_args, parse_pose, serve_until_signalled, standin_parser

_REPUBLISH = 0.1
"""Wall-clock seconds between re-published messages while a strict-lockstep world waits."""
_EPSILON = 1e-6
"""Simulated seconds below which two times count as the same (float rounding)."""


def _stamp(seconds: float) -> Any:
    msg = Clock().clock
    msg.sec, msg.nanosec = divmod(round(seconds * 1e9), 1_000_000_000)
    return msg


class SimBase:
    """The node; :meth:`start` runs it in threads, :meth:`stop` ends it."""

    def __init__(
        self,
        world: World,
        *,
        namespace: str = "",
        rate: float = 50.0,
        cmd_timeout: float = 0.5,
        cmd_vel_type: str = "twist",
        clock: bool = False,
        clock_topic: str = "/clock",
        lease: float = 0.05,
        strict: bool = False,
        imperfections: Imperfections | None = None,
        pose_rate: float = 0.0,
        pose_noise: float = 0.0,
        operator: float = 0.0,
        operator_topic: str = "status",
    ) -> None:
        self.world, self.rate, self.cmd_timeout = world, rate, cmd_timeout
        self.clock, self.lease, self.strict = clock, lease, strict and clock
        self._last: tuple[Sensed, tuple[float, float, float, float, float]] | None = None
        self.imperfections = imperfections or Imperfections()
        self.sim_time = 0.0
        self.commands = 0
        self._cmd_at = -math.inf
        self._anchor = time.monotonic()
        self._cond = threading.Condition()
        self._stopping = False
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node(
            "sim_base", namespace=namespace or None, context=self._context
        )
        self._odom = self.node.create_publisher(Odometry, "odom", 10)
        self._scan = self.node.create_publisher(LaserScan, "scan", 10)
        self._contact = self.node.create_publisher(Bool, "contact", 10)
        self._clock = self.node.create_publisher(Clock, clock_topic, 10) if clock else None
        self._pose = (
            self.node.create_publisher(PoseWithCovarianceStamped, "amcl_pose", 10)
            if pose_rate > 0
            else None
        )
        self.pose_rate, self.pose_noise = pose_rate, pose_noise
        self._pose_due = 0.0
        self._pose_rng = np.random.default_rng(imperfections.seed if imperfections else 0)
        self.operator = operator
        self.carried = 0
        """Times the stand-in's operator carried the base clear."""
        self._carry_at = math.inf  # wall time the operator gets to a stuck base
        self._carry_rng = np.random.default_rng((imperfections.seed if imperfections else 0) + 1)
        if operator > 0:
            self.node.create_subscription(DiagnosticArray, operator_topic, self._on_diagnostics, 10)
        stamped = cmd_vel_type == "twist_stamped"
        self.node.create_subscription(
            TwistStamped if stamped else Twist,
            "cmd_vel",
            self._on_stamped if stamped else self._on_cmd,
            10,
        )
        self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, name="sim-base-ros", daemon=True)
        self._runner = threading.Thread(target=self._run, name="sim-base-world", daemon=True)

    def start(self) -> SimBase:
        self._spinner.start()
        self._runner.start()
        return self

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._runner.join(timeout=5.0)
        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self._context.try_shutdown()
        self._spinner.join(timeout=2.0)
        self.world.close()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:
            if self._context.ok():
                raise

    def _on_stamped(self, msg: Any) -> None:
        stamp = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)
        self._on_cmd(msg.twist, stamp)

    def _on_cmd(self, twist: Any, stamp: float | None = None) -> None:
        with self._cond:
            # a command stamped on this world's clock counts from when it was sent: the lease
            # then ends exactly where its sender's next command is due (exact lockstep)
            sent = stamp if stamp is not None and abs(stamp - self.sim_time) <= 1.0 else None
            self._cmd_at = self.sim_time if sent is None else max(self._cmd_at, sent)
            self.commands += 1
            self.imperfections.command(self.sim_time, float(twist.linear.x), float(twist.angular.z))
            self._cond.notify_all()

    def _on_diagnostics(self, msg: Any) -> None:
        """A driver asking for an operator (``state: operator_needed`` in its diagnostics) gets
        one ``operator`` wall-clock seconds later."""
        asking = any(
            v.key == "state" and v.value == "operator_needed" for s in msg.status for v in s.values
        )
        with self._cond:
            if asking and self._carry_at == math.inf:
                self._carry_at = time.monotonic() + self.operator
                self._cond.notify_all()

    def _carry_if_due(self) -> None:
        """The operator sets the base down at rest somewhere clear, and sets its pose (as with
        an initial pose in RViz): odometry restarts at the true pose (lock held)."""
        if time.monotonic() < self._carry_at:
            return
        self._carry_at = math.inf
        x, y, yaw = self.world.carry(self._carry_rng)
        self.imperfections.restart()
        self.carried += 1
        print(
            f"sim_base: operator carried the base to ({x:.2f}, {y:.2f}, {yaw:.2f}) "
            f"[{self.carried}]",
            file=sys.stderr,
            flush=True,
        )

    # -- the world's loop --------------------------------------------------------------------------

    def _run(self) -> None:
        tick = 1.0 / self.rate
        self._anchor = time.monotonic()  # wall time at which sim time 0 passed (real-time pace)
        ticks = 0
        with self._cond:
            while not self._stopping:
                driven = self.clock and self.sim_time < self._cmd_at + self.lease - _EPSILON
                if not driven and self.strict and self._last is not None:
                    self._cond.wait(_REPUBLISH)  # wait for the driver, seen alive meanwhile
                    if not self._stopping:
                        self._emit(*self._last)
                    continue
                if not driven:  # keep real-time pace (woken early by a command)
                    due = self._anchor + self.sim_time + tick
                    if time.monotonic() < due:
                        self._cond.wait(due - time.monotonic())
                        continue
                self._carry_if_due()
                fresh = self.cmd_timeout <= 0 or self.sim_time - self._cmd_at <= self.cmd_timeout
                if not fresh:
                    self.imperfections.command(self.sim_time, 0.0, 0.0)
                linear, angular = self.imperfections.drive(self.sim_time, tick)
                self._cond.release()
                try:  # the physics and the publishing run without holding the lock
                    sensed = self.world.advance(linear, angular, tick)
                finally:
                    self._cond.acquire()
                ticks += 1
                self.sim_time = ticks / self.rate  # counted, not summed: no drift off the grid
                if driven:
                    self._anchor = time.monotonic() - self.sim_time
                self._publish(sensed, tick)

    def _publish(self, sensed: Sensed, tick: float) -> None:
        odometry = self.imperfections.odometry(
            sensed.x, sensed.y, sensed.yaw, sensed.linear, sensed.angular, tick
        )
        self._last = (sensed, odometry)
        self._emit(*self._last)

    def _publish_fix(self, publisher: Any, stamp: Any, sensed: Sensed) -> None:
        """A localisation system's fix (AMCL's ``amcl_pose``): the true pose, with noise."""
        dx, dy, dyaw = (
            self._pose_rng.normal(0.0, self.pose_noise, size=3) if self.pose_noise else (0, 0, 0)
        )
        publisher.publish(
            _fix_message(stamp, sensed.x + dx, sensed.y + dy, sensed.yaw + dyaw, self.pose_noise)
        )

    def _emit(self, sensed: Sensed, odometry: tuple[float, float, float, float, float]) -> None:
        if self.clock:
            stamp = _stamp(self.sim_time)
        else:  # the wall time the tick stands for: a starved loop catching up is not late data
            late = time.monotonic() - (self._anchor + self.sim_time)
            stamp = _stamp(time.time() - max(0.0, late))
        x, y, yaw, linear, angular = odometry
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = "odom"
        odom.child_frame_id = "base_link"
        odom.pose.pose.position.x = x
        odom.pose.pose.position.y = y
        odom.pose.pose.orientation.z = math.sin(yaw / 2)
        odom.pose.pose.orientation.w = math.cos(yaw / 2)
        odom.twist.twist.linear.x = linear
        odom.twist.twist.angular.z = angular
        self._odom.publish(odom)
        self._contact.publish(Bool(data=sensed.touching))
        angles = self.world.beam_angles
        if angles:
            scan = LaserScan()
            scan.header.stamp = stamp
            scan.header.frame_id = "laser"
            scan.angle_min = angles[0]
            scan.angle_increment = (2 * math.pi) / len(angles)
            scan.angle_max = scan.angle_min + scan.angle_increment * (len(angles) - 1)
            scan.range_min = 0.0
            scan.range_max = self.world.scan_range
            scan.ranges = [float(b) for b in sensed.beams]
            self._scan.publish(scan)
        if self._pose is not None and self.sim_time >= self._pose_due - _EPSILON:
            self._pose_due = self.sim_time + 1.0 / self.pose_rate
            self._publish_fix(self._pose, stamp, sensed)
        if self._clock is not None:  # last: whoever wakes on it finds the tick's sensor data
            msg = Clock()
            msg.clock = stamp
            self._clock.publish(msg)


def _fix_message(
    stamp: Any, x: float, y: float, yaw: float, sigma: float
) -> PoseWithCovarianceStamped:
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = "map"
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z = math.sin(yaw / 2)
    msg.pose.pose.orientation.w = math.cos(yaw / 2)
    variance = max(sigma, 1e-3) ** 2
    msg.pose.covariance[0] = msg.pose.covariance[7] = msg.pose.covariance[35] = variance
    return msg


def _world(args: Any) -> World:
    if args.world == "pybullet":
        return PyBulletWorld(
            layout=args.layout,
            layout_seed=args.layout_seed,
            arena_size=args.arena_size,
            robot=args.robot,
            rate=args.rate,
            start=args.start,
            beams=args.rays,
            scan_range=args.scan_range,
        )
    return KinematicWorld(
        layout=args.layout,
        layout_seed=args.layout_seed,
        arena_size=args.arena_size,
        radius=args.radius,
        start=args.start or (0.0, 0.0, 0.0),
        beams=args.rays,
        scan_range=args.scan_range,
        mount=args.scan_mount,
    )


def main(argv: list[str] | None = None) -> int:
    p = standin_parser("python -m bridges.ros2.sim_base", __doc__.splitlines()[0])
    p.add_argument("--namespace", default="", help="namespace of the topics (e.g. /robot1)")
    p.add_argument("--world", choices=("kinematic", "pybullet"), default="kinematic")
    p.add_argument("--robot", default="diffbot", help="PyBullet base model (diffbot, husky)")
    p.add_argument(
        "--rays", "--beams", type=int, default=None, dest="rays",
        help="LaserScan beams, evenly spaced all around (0: no scan; default 360 kinematic, "
        "16 pybullet)",
    )  # fmt: skip
    p.add_argument("--scan-range", type=float, default=None, help="scan range, m (6; 2 pybullet)")
    p.add_argument(
        "--scan-mount",
        type=parse_pose,
        default=(0.0, 0.0, 0.0),
        help="kinematic world: the laser's X,Y,YAW in the base frame (its scan is from there)",
    )
    p.add_argument("--cmd-vel-type", choices=("twist", "twist_stamped"), default="twist")
    p.add_argument("--clock", action="store_true", help="publish simulated time; lockstep")
    p.add_argument(
        "--strict",
        action="store_true",
        help="with --clock: never advance without a command in force (no real-time pace when "
        "the driver is slow: results independent of the machine's load)",
    )
    p.add_argument("--clock-topic", default="/clock", help="where --clock publishes")
    p.add_argument(
        "--lease",
        type=float,
        default=None,
        help="with --clock: simulated seconds a command lets the world run ahead (default: "
        "a 20 Hz command interval)",
    )
    p.add_argument("--latency", type=float, default=0.0, help="command latency, s")
    p.add_argument("--accel", type=float, default=0.0, help="linear acceleration limit, m/s²")
    p.add_argument("--angular-accel", type=float, default=0.0, help="yaw acceleration, rad/s²")
    p.add_argument("--odom-noise", type=float, default=0.0, help="relative odometry noise")
    p.add_argument("--odom-drift", type=float, default=0.0, help="odometry scale / heading drift")
    p.add_argument("--seed", type=int, default=0, help="seed of the odometry noise")
    p.add_argument(
        "--pose-rate",
        type=float,
        default=0.0,
        help="publish a localisation fix (PoseWithCovarianceStamped on amcl_pose, the true "
        "pose: what AMCL would give) at this rate, Hz (0: none)",
    )
    p.add_argument("--pose-noise", type=float, default=0.0, help="its noise, m (and rad)")
    p.add_argument(
        "--operator",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="play a site operator: when the driver asks for one (state operator_needed on its "
        "diagnostics), carry the base to a free place this many seconds later (0: nobody comes)",
    )
    p.add_argument(
        "--operator-topic", default="status", help="the driver's diagnostics (DiagnosticArray)"
    )
    p.set_defaults(rate=None, start=None)
    args = p.parse_args(argv)
    pybullet = args.world == "pybullet"
    args.rate = args.rate or (30.0 if pybullet else 50.0)
    args.rays = (16 if pybullet else 360) if args.rays is None else args.rays
    args.scan_range = args.scan_range or (2.0 if pybullet else 6.0)
    args.lease = args.lease or 1 / 20
    check_standin_args(p, args)
    if args.rays < 0 or args.lease <= 0 or args.scan_range <= 0 or args.operator < 0:
        p.error("--rays and --operator must be >= 0, --lease and --scan-range > 0")
    try:
        imperfections = Imperfections(
            latency=args.latency,
            accel=args.accel,
            angular_accel=args.angular_accel,
            odom_noise=args.odom_noise,
            odom_drift=args.odom_drift,
            seed=args.seed,
        )
    except ValueError as exc:
        p.error(str(exc))
    base = SimBase(
        _world(args),
        namespace=args.namespace,
        rate=args.rate,
        cmd_timeout=args.cmd_timeout,
        cmd_vel_type=args.cmd_vel_type,
        clock=args.clock,
        clock_topic=args.clock_topic,
        lease=args.lease,
        strict=args.strict,
        imperfections=imperfections,
        pose_rate=args.pose_rate,
        pose_noise=args.pose_noise,
        operator=args.operator,
        operator_topic=args.operator_topic,
    ).start()
    banner = (
        f"sim_base: {args.world} world serving {base.node.get_namespace()} at {args.rate:g} Hz"
        + (f", clock on {args.clock_topic}" if args.clock else "")
    )
    return serve_until_signalled(banner, base.stop)


if __name__ == "__main__":
    sys.exit(main())
