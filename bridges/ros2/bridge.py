"""The ROS 2 bridge: drive any base that takes ``geometry_msgs/Twist`` or ``TwistStamped`` on
``cmd_vel`` and reports ``nav_msgs/Odometry`` on ``odom`` (optionally a ``LaserScan`` for
ranges, ``std_msgs/Bool`` topics for the bumper and an emergency stop).

The bridge is one node (``fedrl_bridge``) with an rclpy context of its own (several bridges, or
a bridge inside a program that uses rclpy itself, share no global state), spun in a daemon
thread. Standard ROS arguments apply (``ros_args``: ``-r __ns:=/robot2``, ``-r
cmd_vel:=/base/cmd_vel``, ``-p max_linear:=0.8``); every option is a read-only node parameter.
QoS is set per topic (:mod:`bridges.ros2.config`). With ``use_sim_time`` the bridge's clock is
the simulator's ``/clock``. An operator status (``diagnostic_msgs/DiagnosticArray``) goes out on
``status_topic``.

Steps run in real time over the newest odometry, with the command stream and the safety rules
of :mod:`bridges.realtime`; a real robot cannot teleport, so ``reset`` raises
:class:`~bridges.ResetNotSupportedError` and ``recover`` backs the base away from contact. Set
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` when the robot's nodes run on the same machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from typing import Any

from bridges.base import BridgeError, BridgeStatus, RobotState
from bridges.geometry import Pose2D, ray_angles, wrap_angle, yaw_from_quaternion
from bridges.options import build_options
from bridges.realtime import RealtimeBridge
from bridges.ros2.config import QosSpec, Ros2Config
from bridges.ros2.scan import scan_ranges

try:
    import rclpy
    import rclpy.context
    import rclpy.executors
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseWithCovarianceStamped, Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.clock import Clock
    from rclpy.clock_type import ClockType
    from rclpy.duration import Duration
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock as ClockMsg
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Bool
except ImportError as exc:  # the registry turns this into "install fedrl[ros2]"
    raise ModuleNotFoundError(
        f"the ros2 bridge needs rclpy and the ROS 2 message packages: {exc}", name="rclpy"
    ) from exc

__all__ = ["Ros2Bridge", "Ros2Config", "scan_ranges", "yaw_of"]

log = logging.getLogger("bridges")

_NOT_PARAMETERS = ("namespace", "node_name", "ros_args", "use_sim_time")
"""Options that are not node parameters: the first two are remaps (``__ns``, ``__node``),
``use_sim_time`` is rclpy's own parameter."""
_LEVELS = {"ok": DiagnosticStatus.OK, "closed": DiagnosticStatus.STALE}
_WARN = ("estop", "recovering", "feedback_lost")
_TWIST_TYPES = {
    "twist": "geometry_msgs/msg/Twist",
    "twist_stamped": "geometry_msgs/msg/TwistStamped",
}
"""``cmd_vel_type`` values and the ROS type names they publish."""
_STAMP_RESTART = 5.0
"""Seconds an odometry stamp may go back and still be old data; further back is a restart."""
_LOG_FIRST = 3
_LOG_EVERY = 500
"""Dropped odometry is logged for the first few messages, then every this many."""
_UNHEARD_GRACE = 3.0
"""Seconds from a bridge's first motion command before it warns that nothing subscribes to
``cmd_vel`` (DDS discovery of a base can take a second or two, longer on a loaded host)."""
_DELIVERY_WAIT = 0.3
"""Seconds ``close`` gives its last zero command and its last (STALE) status to go out before
it destroys the node. In asynchronous mode ``publish()`` only queues, and a participant
destroyed meanwhile drops what its sending thread has not sent yet: measured (2026-12-18,
status topic off), 1 close in 30 left the base's last command the driving one, and with the
status topic on the STALE status was lost in about 1 close in 4. The wait ends early once
every matched subscriber acknowledged (or none is matched); a reliable subscriber of Fast DDS
usually acknowledges only at the writer's next heartbeat (~2.4 s here), so with one the wait
usually runs its length. The sending thread sends within a millisecond or so."""


def _seconds(stamp: tuple[int, int]) -> float:
    return float(stamp[0]) + 1e-9 * float(stamp[1])


def yaw_of(q: Any) -> float:
    """Heading of a ``geometry_msgs/Quaternion`` (rotation about z; roll and pitch ignored)."""
    return yaw_from_quaternion(q.x, q.y, q.z, q.w)


def _odom_pose(sample: Any) -> Pose2D:
    p = sample.pose.pose
    return Pose2D(float(p.position.x), float(p.position.y), yaw_of(p.orientation))


def _profile(spec: QosSpec) -> QoSProfile:
    return QoSProfile(
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(
            DurabilityPolicy.TRANSIENT_LOCAL if spec.transient_local else DurabilityPolicy.VOLATILE
        ),
    )


PUBLICATION_MODE_VARIABLE = "RMW_FASTRTPS_PUBLICATION_MODE"


@contextlib.contextmanager
def asynchronous_publication() -> Iterator[None]:
    """Within it, a new DDS participant of rmw_fastrtps publishes asynchronously, unless the
    environment already sets :data:`PUBLICATION_MODE_VARIABLE` (the user's choice is kept);
    the environment is as it was afterwards.

    In rmw_fastrtps's default (synchronous) mode ``publish()`` sends in the caller's thread,
    through Fast DDS's shared-memory transport to the readers on the same host. A reader's
    process stopped (SIGSTOP, a debugger, a hung driver) while it holds that transport's lock
    between processes blocks every ``publish()`` to the topic for ~1 s at a time, and the
    healthy readers get nothing meanwhile: measured, 5 of 60 freezes stalled the bridge's
    ``cmd_vel`` for 1.0-1.2 s, its zero included, and 0 of 60 in asynchronous mode (a Fast DDS
    thread sends; ``publish()`` only queues). Other processes need nothing set."""
    if PUBLICATION_MODE_VARIABLE in os.environ:
        yield
        return
    os.environ[PUBLICATION_MODE_VARIABLE] = "ASYNCHRONOUS"
    try:
        yield
    finally:
        os.environ.pop(PUBLICATION_MODE_VARIABLE, None)


class Ros2Bridge(RealtimeBridge):
    """A real (or simulated) base behind ROS 2 topics. Options: :class:`Ros2Config`."""

    name = "ros2"

    def __init__(self, **options: Any) -> None:
        config = build_options(Ros2Config, options, owner="bridge 'ros2'")
        self._context = rclpy.context.Context()
        args = ["fedrl", "--ros-args", *config.ros_args] if config.ros_args else None
        try:
            rclpy.init(args=args, context=self._context)
        except Exception as exc:  # rclpy's argument errors are RCLError / ValueError
            raise ValueError(f"bridge 'ros2': bad ROS arguments {config.ros_args}: {exc}") from exc
        try:
            with asynchronous_publication():  # (the participant is made with the first node)
                self._node = rclpy.create_node(
                    config.node_name,
                    namespace=config.namespace or None,
                    context=self._context,
                    parameter_overrides=(
                        [Parameter("use_sim_time", value=True)] if config.use_sim_time else None
                    ),
                )
            config = self._with_parameters(config)
            super().__init__(config)
            self.config = config
            self._setup(config)
        except BaseException:
            self._context.try_shutdown()
            raise

    def _with_parameters(self, config: Ros2Config) -> Ros2Config:
        """Declare every option as a read-only node parameter; ``-p`` overrides win."""
        values: dict[str, Any] = {}
        for field in dataclasses.fields(config):
            if field.name in _NOT_PARAMETERS:
                continue
            value = getattr(config, field.name)
            descriptor = ParameterDescriptor(read_only=True, dynamic_typing=True)
            values[field.name] = self._node.declare_parameter(field.name, value, descriptor).value
        sim_time = bool(self._node.get_parameter("use_sim_time").value)
        try:
            return dataclasses.replace(config, **values, use_sim_time=sim_time)
        except ValueError as exc:
            raise ValueError(f"bridge 'ros2' (node parameters): {exc}") from exc

    def _setup(self, config: Ros2Config) -> None:
        node = self._node
        self._angles = ray_angles(config.rays, config.ray_fov)
        self._mount = (config.scan_x, config.scan_y, config.scan_yaw)
        self._scan: Any = None
        self._scan_received = -math.inf
        self._sim_now = 0.0
        self._clock_wall = time.monotonic()  # silent since the bridge opened
        self._clock_seen = False
        self._lockstep = config.use_sim_time
        stamped = config.cmd_vel_type == "twist_stamped"
        self._twist_type = TwistStamped if stamped else Twist
        self._first_drive: float | None = None
        self._listener_awaited = False
        self._unheard_checked = -math.inf
        self._unheard_warned: str | None = None
        self._pub = node.create_publisher(
            self._twist_type,
            config.cmd_vel_topic,
            _profile(config.qos("cmd_vel_qos")),
            event_callbacks=PublisherEventCallbacks(
                incompatible_qos=self._incompatible("cmd_vel_qos", config.cmd_vel_topic)
            ),
        )
        self.odometry_repeats = 0
        """Odometry messages dropped as old data (a stamp no newer than the newest taken)."""
        self._odom_stamp: tuple[int, int] | None = None
        self._repeating = 0  # repeats since the last message with a new stamp
        self._subscribe(Odometry, "odom", self._on_odometry)
        if config.scan_topic:
            self._subscribe(LaserScan, "scan", self._on_scan)
        if config.contact_topic:
            self._subscribe(Bool, "contact", lambda m: self._note_contact(bool(m.data)))
        self._estop_heard = time.monotonic()  # (silence counts from the bridge's start)
        self._estop_silent = False  # held engaged by estop_timeout
        if config.estop_topic:
            self._subscribe(Bool, "estop", self._on_estop)
            if not config.qos("estop_qos").transient_local:
                self._latched_estop(config.estop_topic)
            if config.estop_timeout:
                steady = Clock(clock_type=ClockType.STEADY_TIME)
                check = min(0.05, config.estop_timeout / 4)
                node.create_timer(check, self._check_estop_heard, clock=steady)
        self._map_from_odom: Pose2D | None = None
        """The map -> odom correction from the latest localisation message (``pose_topic``)."""
        if config.pose_topic:
            self._subscribe(PoseWithCovarianceStamped, "pose", self._on_pose)
        if config.use_sim_time:
            node.create_subscription(ClockMsg, config.clock_topic, self._on_clock, 10)
        self._status_pub = None
        if config.status_topic:
            self._status_pub = node.create_publisher(
                DiagnosticArray, config.status_topic, _profile(config.qos("status_qos"))
            )
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            # (a lambda: a newer rclpy passes a TimerInfo to a callback that takes an argument)
            # (the status now, unless a change is still on its way to subscribers: it would
            # overtake it, _with_settled_status)
            node.create_timer(
                config.status_period,
                lambda: self._with_settled_status(self._publish_status),
                clock=steady,
            )
            self.add_status_listener(self._publish_status)  # (on the bridge's status thread)
        self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
        self._executor.add_node(node)
        self._spinner = threading.Thread(
            target=self._spin, name=f"ros2-bridge-{node.get_name()}", daemon=True
        )
        self._spinner.start()
        self._start_stream()

    def _subscribe(self, msg_type: Any, which: str, callback: Any) -> None:
        key, topic = f"{which}_qos", getattr(self.config, f"{which}_topic")
        self._node.create_subscription(
            msg_type,
            topic,
            callback,
            _profile(self.config.qos(key)),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=self._incompatible(key, topic)
            ),
        )

    def _on_odometry(self, msg: Any) -> None:
        """Odometry, unless its stamp is no newer than the newest taken: that is old data sent
        again (a driver that lost its hardware and republishes its last message, a relay
        replaying a cache, a bag played in a loop), and counting it as fresh would let the
        base drive blind. It is dropped, as the CAN bridge drops a frame whose counter does not
        move on, so the feedback goes stale and the base stops after ``odom_timeout``.

        A zero stamp (a driver that stamps nothing) says nothing and is taken as it comes. A
        stamp more than :data:`_STAMP_RESTART` seconds back is a new start (a restarted driver,
        a base's clock set back), taken with a warning: refusing it would hold the base still
        until its clock caught up. On simulated time a repeat is old only once the clock has
        moved past its stamp: a simulator in strict lockstep re-publishes its state, stamped
        with its paused clock, while it waits for the next step. Odometry that comes before
        the first clock message is not taken: its arrival would be dated at simulated time
        0, and the first clock message would make it look the clock's whole time old."""
        if self.config.use_sim_time and not self._clock_seen:
            return  # (its arrival cannot be put on the simulator's clock before it is known)
        stamp = (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))
        newest = self._odom_stamp
        if newest is not None and stamp != (0, 0) and stamp <= newest:
            back = _seconds(newest) - _seconds(stamp)
            if back > _STAMP_RESTART:
                log.warning(
                    "bridge ros2: odometry stamps on %r went back %.1f s: taken as a restart "
                    "of the base's driver or clock",
                    self.topic(self.config.odom_topic),
                    back,
                )
            elif stamp < newest or self._moved_past(stamp):
                self.odometry_repeats += 1
                self._repeating += 1
                n = self.odometry_repeats
                if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
                    log.warning(
                        "bridge ros2: odometry on %r is no newer than the message before "
                        "(stamp %d.%09d, newest %d.%09d): dropped as old data (%d so far)",
                        self.topic(self.config.odom_topic),
                        *stamp,
                        *newest,
                        n,
                    )
                return
        if stamp != (0, 0):
            self._odom_stamp = stamp
        self._repeating = 0
        self._odometry_arrived(msg)

    def _moved_past(self, stamp: tuple[int, int]) -> bool:
        """Whether the bridge's clock is past ``stamp``: on the wall clock always (it moved
        since that stamp's first message, and the base's clock may be set apart from ours)."""
        if not self.config.use_sim_time:
            return True
        return _seconds(stamp) < self._sim_now

    def _on_estop(self, msg: Any) -> None:
        self._estop_heard = time.monotonic()
        self._estop_silent = False
        self._note_estop(bool(msg.data))

    def _check_estop_heard(self) -> None:
        """With ``estop_timeout``: an e-stop silent for longer counts as engaged (wall clock:
        the e-stop's radio and node run on it, simulated or not), until a message says false."""
        silent = time.monotonic() - self._estop_heard
        if silent <= self.config.estop_timeout or self._estop_silent:
            return
        self._estop_silent = True
        self._note_estop(
            True,
            f"no message on {self.topic(self.config.estop_topic)!r} for {silent:.2f} s "
            f"(estop_timeout={self.config.estop_timeout:g} s): the e-stop counts as engaged "
            "until it says false",
        )

    def _latched_estop(self, topic: str) -> None:
        """A second e-stop subscription, reliable and transient local, for an e-stop node that
        publishes latched, on change only: a volatile subscription (the default, which matches
        every publisher) never gets the value such a node sent before the bridge started, so
        an e-stop pressed then would go unseen and the base would drive. This one matches only
        latched publishers and gets their last value when it does; with any other it is
        incompatible and silent (the first subscription hears those)."""

        self._node.create_subscription(
            Bool,
            topic,
            self._on_estop,
            QoSProfile(
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            ),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda _event: None),
        )

    def _incompatible(self, key: str, topic: str) -> Any:
        def warn(event: Any) -> None:
            log.warning(
                "bridge ros2: a peer on %r has QoS incompatible with this bridge's "
                "(%s = %r; policy %s): no messages pass between them; set %s to match it",
                self.topic(topic),
                key,
                getattr(self.config, key),
                QoSPolicyKind(event.last_policy_kind).name,
                key,
            )

        return warn

    @property
    def range_angles(self) -> tuple[float, ...]:
        return self._angles

    @property
    def range_max(self) -> float:
        return self.config.ray_length if self._angles else math.inf

    @property
    def node_namespace(self) -> str:
        """The node's effective namespace (after ``-r __ns:=`` remaps)."""
        return str(self._node.get_namespace())

    def topic(self, name: str) -> str:
        """The full name a topic option resolves to (namespace and remaps applied)."""
        return str(self._node.resolve_topic_name(name))

    @property
    def command_subscribers(self) -> int:
        """Subscriptions matched to the bridge's ``cmd_vel`` publisher now (type and QoS
        compatible, discovered): 0 means the base hears none of the commands."""
        return int(self._pub.get_subscription_count())

    def _check_heard(self) -> None:
        """Warn when the bridge drives and nothing subscribes to its commands: the base stands
        still while steps report no error. A subscriber of another type on the topic (a Jazzy
        base taking ``TwistStamped``) is named, with the option that fixes it. Checked at most
        once a second, from :data:`_UNHEARD_GRACE` after the first motion command; a warning
        is repeated only when what it says changes (the base's subscription was discovered
        since)."""
        now = time.monotonic()
        if self._first_drive is None:
            self._first_drive = now
        if now - self._first_drive < _UNHEARD_GRACE or now - self._unheard_checked < 1.0:
            return
        self._unheard_checked = now
        if self.command_subscribers > 0:
            self._unheard_warned = None
            return
        topic = self.topic(self.config.cmd_vel_topic)
        ours = _TWIST_TYPES[self.config.cmd_vel_type]
        others = sorted(
            {
                info.topic_type
                for info in self._node.get_subscriptions_info_by_topic(topic)
                if info.topic_type != ours
            }
        )
        if others:
            want = [t for t, v in _TWIST_TYPES.items() if v in others]
            fix = f"set cmd_vel_type = {want[0]!r}" if want else "the base needs another bridge"
            message = (
                f"nothing subscribes to {topic!r} as {ours}, so the base gets no commands; "
                f"it subscribes as {', '.join(others)}: {fix}"
            )
        else:
            message = (
                f"nothing subscribes to {topic!r}, so no base gets the commands (is the base "
                "running, on this ROS domain? is cmd_vel_topic its topic?)"
            )
        if message != self._unheard_warned:
            self._unheard_warned = message
            log.warning("bridge ros2: %s", message)

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # the context was shut down under the executor: that is close()
            if self._context.ok():
                raise

    def _on_scan(self, msg: Any) -> None:
        with self._cond:
            self._scan, self._scan_received = msg, self._now()
            self._cond.notify_all()

    def _on_pose(self, msg: Any) -> None:
        """A localisation fix: the correction that puts the latest odometry pose there.

        Poses are in the map frame from the first fix on. The geofence's centre, taken where
        the bridge first saw the base, moves into the map frame with them if it was taken
        in odometry's (a fix that came after it): else the base would seem to jump by the
        offset between the frames, out of its geofence or inside it wherever it is. Later
        fixes leave it: a place on the map stays put while odometry drifts."""
        p = msg.pose.pose
        fix = Pose2D(float(p.position.x), float(p.position.y), yaw_of(p.orientation))
        with self._cond:
            if self._sample is None:
                return
            first = self._map_from_odom is None
            self._map_from_odom = fix.compose(_odom_pose(self._sample).inverse())
            if first and self._home is not None:
                home = self._map_from_odom.compose(Pose2D(*self._home, 0.0))
                self._home = (home.x, home.y)

    def _on_clock(self, msg: Any) -> None:
        with self._cond:
            now = float(msg.clock.sec) + 1e-9 * float(msg.clock.nanosec)
            if self._clock_seen and now < self._sim_now:  # a simulator reset
                problem = (
                    f"the clock on {self.topic(self.config.clock_topic)!r} went back from "
                    f"{self._sim_now:.3f} s to {now:.3f} s (a simulator reset?)"
                )
                self._sim_now = now
                self._scan_received = -math.inf
                self._odom_stamp = None  # (its stamps start again too)
                self._clock_went_back(problem)
            self._sim_now = now
            self._clock_wall = time.monotonic()
            self._clock_seen = True
            self._cond.notify_all()

    # -- the clock ---------------------------------------------------------------------------------

    def _now(self) -> float:
        return self._sim_now if self.config.use_sim_time else time.monotonic()

    def _wait(self, timeout: float) -> None:
        # with sim time every /clock message notifies; the cap re-checks a clock that stopped
        self._cond.wait(min(timeout, 0.05) if self.config.use_sim_time else timeout)

    def _stamp(self) -> Any:
        """Now as a ``builtin_interfaces/Time``: the simulator's time with ``use_sim_time``."""
        if not self.config.use_sim_time:
            return self._node.get_clock().now().to_msg()
        stamp = ClockMsg().clock
        stamp.sec, stamp.nanosec = divmod(round(self._sim_now * 1e9), 1_000_000_000)
        return stamp

    def _clock_problem(self) -> str | None:
        if not self.config.use_sim_time:
            return None
        topic = self.topic(self.config.clock_topic)
        silent = time.monotonic() - self._clock_wall
        if not self._clock_seen:  # a simulator may still be starting
            if silent <= self.config.startup_timeout:
                return None
            return f"no clock on {topic!r} for {silent:.1f} s (use_sim_time: is a simulator up?)"
        if silent <= max(1.0, self.config.odom_timeout):
            return None
        return f"the clock on {topic!r} stopped {silent:.1f} s ago (use_sim_time)"

    def _stale_sensors(self, now: float) -> str | None:
        if not self._angles or now - self._scan_received <= self.config.odom_timeout:
            return None
        return f"no scan on {self.topic(self.config.scan_topic)!r} for {self.config.odom_timeout} s"

    # -- RealtimeBridge hooks --------------------------------------------------------------------

    def _read_state(self) -> RobotState:
        """The first read that finds odometry also waits, up to :data:`_UNHEARD_GRACE`, until
        a subscriber on ``cmd_vel`` is matched, and reads again: DDS matches each pair of
        endpoints on its own, so odometry may flow a second before the base hears the
        bridge, and an episode's first commands would go nowhere. Without a subscriber by
        then the bridge goes on, and warns once it drives (:meth:`_check_heard`).

        On simulated time the first read waits, up to ``startup_timeout`` of wall time, for
        the simulator's first clock message: until then the bridge's clock reads 0, and a
        wait measured on it would end as soon as the clock jumps to the simulator's time."""
        if self.config.use_sim_time:
            deadline = time.monotonic() + self.config.startup_timeout
            with self._cond:
                while not self._clock_seen and time.monotonic() < deadline:
                    self._cond.wait(0.05)
        state = super()._read_state()
        if not self._listener_awaited:
            self._listener_awaited = True
            if self.command_subscribers == 0:
                deadline = time.monotonic() + _UNHEARD_GRACE
                while self.command_subscribers == 0 and time.monotonic() < deadline:
                    time.sleep(0.02)
                state = super()._read_state()
        return state

    def _send(self, linear: float, angular: float) -> None:
        if not self._context.ok():
            raise BridgeError("the ROS 2 context was shut down")
        msg = self._twist_type()
        twist = msg
        if self._twist_type is TwistStamped:
            msg.header.stamp = self._stamp()
            msg.header.frame_id = self.config.frame_id
            twist = msg.twist
        twist.linear.x = float(linear)
        twist.angular.z = float(angular)
        self._pub.publish(msg)
        if linear or angular:
            try:
                self._check_heard()
            except Exception as exc:  # a diagnostic must never fault the command stream
                log.debug("bridge ros2: cannot check who hears cmd_vel: %s", exc)

    def _source(self) -> tuple[str, str]:
        where = f"on {self.topic(self.config.odom_topic)!r}"
        if self._repeating:
            return (
                where,
                f"the {self._repeating} message(s) since then are no newer: the base's "
                "driver is sending old data again; is its hardware connected?",
            )
        return where, "is the robot running, on this ROS domain?"

    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        twist = sample.twist.twist
        pose = _odom_pose(sample)
        if self._map_from_odom is not None:
            pose = self._map_from_odom.compose(pose)
        ranges = None
        if self._angles:
            scan = self._scan
            ranges = (
                scan_ranges(scan, self._angles, self.config.ray_length, self._mount)
                if scan is not None
                else tuple(self.config.ray_length for _ in self._angles)
            )
        stamp = sample.header.stamp
        return RobotState(
            x=pose.x,
            y=pose.y,
            yaw=wrap_angle(pose.yaw),
            linear=float(twist.linear.x),
            angular=float(twist.angular.z),
            collided=collided,
            ranges=ranges,
            stamp=float(stamp.sec) + 1e-9 * float(stamp.nanosec),
        )

    # -- operator status -------------------------------------------------------------------------

    def _publish_status(self, status: BridgeStatus | None = None) -> None:
        """Publish ``status`` (a change, from the status thread) or, by default, the status
        now (the periodic timer; the last, STALE one at shutdown)."""
        if self._status_pub is None or not self._context.ok():
            return
        if status is None:
            status = self.status
        level = _LEVELS.get(status.state)
        if level is None:
            level = DiagnosticStatus.WARN if status.state in _WARN else DiagnosticStatus.ERROR
        heard = self.command_subscribers
        values = {
            "state": status.state,
            "command_subscribers": heard,
            "odometry_repeats": self.odometry_repeats,
            **self.annotations,
        }
        message = status.detail or status.state
        unheard = self._unheard_warned if heard == 0 else None  # (set while driving unheard)
        if unheard is not None and level == DiagnosticStatus.OK:
            level, message = DiagnosticStatus.WARN, unheard
        msg = DiagnosticArray()
        msg.header.stamp = self._stamp()
        msg.status = [
            DiagnosticStatus(
                level=level,
                name=f"fedrl: {self._node.get_fully_qualified_name()}",
                message=message,
                hardware_id=self.node_namespace,
                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
            )
        ]
        try:
            self._status_pub.publish(msg)
        except Exception as exc:  # a status message must never stop the robot
            log.debug("status not published: %s", exc)

    def _shutdown(self) -> None:
        self._publish_status()  # a last, STALE one: operators see the bridge went away
        # publish() only queued it, and the last zero before it (asynchronous mode): let both go
        # out before the participant does (_DELIVERY_WAIT)
        deadline = time.monotonic() + _DELIVERY_WAIT
        for publisher in (self._pub, self._status_pub):
            left = deadline - time.monotonic()
            if publisher is None or left <= 0:  # (a negative timeout waits forever)
                continue
            try:
                publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
            except Exception as exc:  # closing must go on
                log.debug("bridge %s: delivery not confirmed: %s", self.name, exc)
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._spinner.join(timeout=2.0)
