"""ROS 2 test helpers: a stand-in base in its own process, and a recorder node in the test's
process that sees what really crosses DDS (the commands the base gets, its odometry) and can
publish an emergency stop, as an operator's node would."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Discovery stays on this machine even when pytest runs outside tox (rclpy reads it at init).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import rclpy
import rclpy.context
import rclpy.executors
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool

from bridges import BridgeTimeoutError
from bridges.ros2 import Ros2Bridge
from bridges.ros2.bridge import _TWIST_TYPES

ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "PYTHONUNBUFFERED": "1"}
PERIOD = 0.1
_names = itertools.count()


class Base:
    """A sim_base process serving one namespace (every test gets its own robot)."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.namespace = f"/fedrl_test_{os.getpid()}_{next(_names)}"
        self.log = tmp_path / f"{self.namespace.strip('/')}.log"
        with open(self.log, "wb") as fh:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bridges.ros2.sim_base", "--namespace", self.namespace,
                 "--rate", "100", *args],
                env=ENV, stdout=fh, stderr=subprocess.STDOUT,
            )  # fmt: skip

    def bridge(self, *, heard: bool = True, **options: Any) -> Ros2Bridge:
        """A bridge to this base, once the base's odometry flows and (with ``heard``) the base's
        ``cmd_vel`` subscription is matched to the bridge's publisher (bounded: 30 s).
        Odometry flowing says nothing about the other direction: DDS matches each pair of
        endpoints on its own, and on a loaded host the base can miss a test's first commands."""
        options = {"namespace": self.namespace, "period": PERIOD, **options}
        deadline = time.monotonic() + 30
        bridge = Ros2Bridge(**options)
        while True:
            try:
                bridge.state()
                if not heard or self._hears(bridge):
                    return bridge
                time.sleep(0.02)
            except BridgeTimeoutError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                bridge.close()
                raise AssertionError(f"sim_base never answered: {self.log.read_text()}")

    def _hears(self, bridge: Ros2Bridge) -> bool:
        """Whether the base's cmd_vel subscription is in the bridge's graph, and every
        subscription the graph lists is matched to the bridge's publisher."""
        topic = bridge.topic(bridge.config.cmd_vel_topic)
        infos = bridge._node.get_subscriptions_info_by_topic(topic)
        ours = _TWIST_TYPES[bridge.config.cmd_vel_type]
        compatible = [i for i in infos if i.topic_type == ours]
        base = any(i.node_name == "sim_base" for i in compatible)
        return base and bridge.command_subscribers >= len(compatible)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@dataclass(frozen=True)
class Sample:
    t: float
    """time.monotonic() when the message arrived in the test process."""
    linear: float
    angular: float


class Recorder:
    """A node of the test's own: records ``cmd_vel`` (Twist, or TwistStamped with ``stamped``),
    ``odom`` and ``status`` (DiagnosticArray) of ``namespace`` as they arrive over DDS, and
    publishes ``estop`` (std_msgs/Bool, reliable + transient local)."""

    def __init__(self, namespace: str, *, stamped: bool = False) -> None:
        self.commands: list[Sample] = []
        self.stamped: list[Any] = []
        """Every TwistStamped received (with ``stamped``)."""
        self.odometry: list[tuple[float, float, float, float]] = []
        """(arrival time, x, y, linear speed)"""
        self.statuses: list[Any] = []
        """DiagnosticStatus messages from ``status``."""
        self.fixes: list[Any] = []
        """PoseWithCovarianceStamped messages from ``amcl_pose`` (a stand-in's true pose)."""
        self._lock = threading.Lock()
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node("recorder", namespace=namespace, context=self._context)
        self._node = self.node
        best_effort = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
        if stamped:
            self._node.create_subscription(TwistStamped, "cmd_vel", self._on_stamped, 50)
        else:
            self._node.create_subscription(Twist, "cmd_vel", self._on_cmd, 50)
        self._node.create_subscription(DiagnosticArray, "status", self._on_status, 50)
        self._node.create_subscription(
            PoseWithCovarianceStamped, "amcl_pose", self.fixes.append, 10
        )
        self._node.create_subscription(Odometry, "odom", self._on_odom, best_effort)
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=QoSDurabilityPolicy.TRANSIENT_LOCAL,
        )
        self._estop = self._node.create_publisher(Bool, "estop", latched)
        self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:
            if self._context.ok():
                raise

    def _on_cmd(self, msg: Any) -> None:
        with self._lock:
            self.commands.append(Sample(time.monotonic(), msg.linear.x, msg.angular.z))

    def _on_stamped(self, msg: Any) -> None:
        with self._lock:
            self.stamped.append(msg)
        self._on_cmd(msg.twist)

    def _on_status(self, msg: Any) -> None:
        with self._lock:
            self.statuses.extend(msg.status)

    def _on_odom(self, msg: Any) -> None:
        p, v = msg.pose.pose.position, msg.twist.twist.linear.x
        with self._lock:
            self.odometry.append((time.monotonic(), p.x, p.y, v))

    def estop(self, engaged: bool) -> None:
        self._estop.publish(Bool(data=engaged))

    def commands_between(self, start: float, end: float = float("inf")) -> list[Sample]:
        with self._lock:
            return [c for c in self.commands if start <= c.t <= end]

    def odometry_since(self, start: float) -> list[tuple[float, float, float, float]]:
        with self._lock:
            return [o for o in self.odometry if o[0] >= start]

    def wait_for(self, predicate: Any, timeout: float = 10.0) -> None:
        """Wait (bounded) until ``predicate(self)`` holds."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            if time.monotonic() > deadline:
                raise AssertionError("condition not met within the time limit")
            time.sleep(0.01)

    def hears(self, bridge: Any, timeout: float = 30.0) -> None:
        """Wait until this recorder receives ``bridge``'s commands. Discovery between two DDS
        participants can take seconds (the base may already be matched while the recorder is
        not), and a test must not time a command stream it cannot see yet."""
        bridge.state()  # starts the bridge's command stream (zero until someone drives)
        self.wait_for(lambda r: len(r.commands) >= 1, timeout)

    def estop_heard(self, timeout: float = 30.0) -> None:
        """Wait until this recorder's e-stop publisher is matched to a subscription (the
        bridge's): a press published before would reach it only once discovery is done, so
        a test that times the halt from the press must not press before."""
        self.wait_for(lambda r: r._estop.get_subscription_count() >= 1, timeout)

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=1.0)
        self._node.destroy_node()
        self._context.try_shutdown()
        self._thread.join(timeout=2.0)


def first_zero_after(recorder: Recorder, start: float, timeout: float = 5.0) -> float:
    """Arrival time of the first zero command after ``start``, waiting up to ``timeout``
    (AssertionError if none comes)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for c in recorder.commands_between(start):
            if c.linear == 0.0 and c.angular == 0.0:
                return c.t
        time.sleep(0.01)
    raise AssertionError(f"no zero command arrived within {timeout} s")
