"""ROS 2 interfaces as bases ship them on Jazzy, over real DDS between processes: TwistStamped
commands, QoS per topic, standard ROS arguments and node parameters, simulated time from a
/clock, the laser's mounting, and the operator status on diagnostics."""

from __future__ import annotations

import logging
import math
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
pytest.importorskip("rclpy")

import itertools

import rclpy.parameter_client
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import ENV, PERIOD, Base, Recorder, first_zero_after
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Bool

from bridges import EmergencyStopError, FeedbackLostError, GeofenceError
from bridges.ros2 import Ros2Bridge
from bridges.ros2.scan import scan_ranges


@pytest.fixture
def recorders() -> Iterator[list[Recorder]]:
    made: list[Recorder] = []
    yield made
    for r in made:
        r.close()


def _moved(base: Base, recorder: Recorder, bridge: Ros2Bridge, steps: int = 8) -> float:
    """Metres the base's odometry moved while the bridge drove it forward."""
    start = time.monotonic()
    for _ in range(steps):
        bridge.step(0.5, 0.0)
    odom = recorder.odometry_since(start)
    return odom[-1][1] - odom[0][1] if odom else 0.0


def test_twist_stamped_commands_drive_a_stamped_base(
    tmp_path: Path, recorders: list[Recorder], caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a base that takes TwistStamped only (as diff_drive_controller on Jazzy)
    base = Base(tmp_path, "--cmd-vel-type", "twist_stamped")
    caplog.set_level(logging.WARNING, logger="bridges")
    fix = "set cmd_vel_type = 'twist_stamped'"
    try:
        watch = Recorder(base.namespace, stamped=True)  # hears no Twist
        recorders.append(watch)
        watch.wait_for(lambda r: len(r.odometry) > 0, timeout=30)  # discovery can lag
        # Execute: a Twist bridge first (it cannot connect: it says so), then a TwistStamped one
        with base.bridge(heard=False) as plain:
            start, deadline = time.monotonic(), time.monotonic() + 20
            while fix not in caplog.text and time.monotonic() < deadline:
                plain.step(0.5, 0.0)
            odom = watch.odometry_since(start)
            heard_plain = plain.command_subscribers
        with base.bridge(cmd_vel_type="twist_stamped", frame_id="base_footprint") as stamped:
            moved = _moved(base, watch, stamped)
            watch.wait_for(lambda r: len(r.stamped) > 0)
    finally:
        base.stop()
    # Assert
    assert fix in caplog.text and "geometry_msgs/msg/TwistStamped" in caplog.text
    assert heard_plain == 0
    assert len(odom) > 10 and odom[-1][1] - odom[0][1] == pytest.approx(0.0, abs=1e-9)
    assert moved == pytest.approx(8 * 0.5 * PERIOD, rel=0.3)
    msg = watch.stamped[-1]
    assert msg.header.frame_id == "base_footprint"
    assert msg.header.stamp.sec > 0


def test_the_first_state_waits_until_the_base_hears_the_bridge(
    recorders: list[Recorder],
) -> None:
    # Prepare: a stand-in whose odometry flows at once but whose cmd_vel subscription comes
    # 1.5 s after the bridge starts (its TwistStamped one does not match a Twist bridge)
    rec = Recorder(f"/fedrl_listen_{os.getpid()}", stamped=True)
    recorders.append(rec)
    odom = rec.node.create_publisher(Odometry, "odom", 10)
    rec.node.create_timer(0.02, lambda: odom.publish(Odometry()))
    got: list[tuple[float, int]] = []
    context = rclpy.context.Context()  # (one DDS participant takes a topic in one type only)
    rclpy.init(context=context)
    try:
        listener = rclpy.create_node(
            "listener", namespace=rec.node.get_namespace(), context=context
        )
        # Execute: state() in a thread; the subscription comes on a participant the bridge has
        # had time to discover (a new endpoint is matched in milliseconds, a new participant
        # can take seconds); not spun, DDS matches it all the same
        with Ros2Bridge(namespace=rec.node.get_namespace(), period=PERIOD) as bridge:
            # (discovery first, bounded: under load it could outlast the bridge's 3 s grace,
            # which starts with the first odometry, and the 1.5 s below; the odometry's
            # subscribers are the recorder's own and the bridge's)
            rec.wait_for(lambda _: odom.get_subscription_count() >= 2, timeout=30)
            rec.wait_for(lambda _: "listener" in bridge._node.get_node_names(), timeout=30)

            def read() -> None:
                bridge.state()
                got.append((time.monotonic(), bridge.command_subscribers))

            reader = threading.Thread(target=read)
            reader.start()
            time.sleep(1.5)
            subscribed = time.monotonic()  # (before: it can be matched, and heard, within)
            listener.create_subscription(Twist, "cmd_vel", lambda _msg: None, 10)
            reader.join(timeout=30)
    finally:
        context.try_shutdown()
    returned, heard = got[0]
    # Assert: state() came back once the subscriber was there, not with the first odometry
    assert heard >= 1
    assert returned > subscribed


def test_a_bridge_nobody_hears_says_so(
    base: Base, recorders: list[Recorder], caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a bridge whose cmd_vel is not the base's topic; an operator's view of its status
    caplog.set_level(logging.WARNING, logger="bridges")
    rec = Recorder(base.namespace)
    recorders.append(rec)
    options = {"cmd_vel_topic": "wrong_cmd_vel", "status_topic": "status", "status_period": 0.2}
    with base.bridge(heard=False, **options) as bridge:
        rec.wait_for(lambda r: len(r.statuses) > 0, timeout=30)
        # Execute: it drives; before the grace period it stays quiet
        bridge.step(0.5, 0.0)
        early = caplog.text
        deadline = time.monotonic() + 20
        while "nothing subscribes" not in caplog.text and time.monotonic() < deadline:
            bridge.step(0.5, 0.0)
        rec.wait_for(lambda r: "nothing subscribes" in r.statuses[-1].message)
        seen = rec.statuses[-1]
        # ... and only the first read waited for a subscriber (recover reads the state twice)
        start = time.monotonic()
        bridge.recover()
        recovered = time.monotonic() - start
    # Assert: one warning in the log, and the operator's status says it at WARN level
    assert "nothing subscribes" not in early
    assert f"nothing subscribes to '{base.namespace}/wrong_cmd_vel'" in caplog.text
    assert "is cmd_vel_topic its topic?" in caplog.text
    assert caplog.text.count("nothing subscribes") == 1
    assert seen.level == b"\x01"
    assert _value(seen, "state") == "ok" and _value(seen, "command_subscribers") == "0"
    assert recovered < 2.0


def test_an_incompatible_publisher_is_named_in_the_log(
    base: Base, recorders: list[Recorder], caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a best-effort odometry publisher, and a bridge asking for reliable odometry
    rec = Recorder(base.namespace)
    recorders.append(rec)
    rec.node.create_publisher(
        Odometry, "odom_best_effort", QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    )
    caplog.set_level(logging.WARNING, logger="bridges")
    # Execute
    with Ros2Bridge(namespace=base.namespace, odom_topic="odom_best_effort", odom_qos="reliable"):
        deadline = time.monotonic() + 10
        while "set odom_qos" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.05)
    # Assert
    assert "odom_best_effort" in caplog.text and "set odom_qos to match it" in caplog.text


@pytest.mark.parametrize("qos", ["reliable,transient_local,1", None])
def test_a_latched_estop_holds_the_base_from_the_start(
    base: Base, recorders: list[Recorder], qos: str | None, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: the e-stop was pressed (latched, transient local) before the bridge started
    caplog.set_level(logging.WARNING)
    rec = Recorder(base.namespace)
    recorders.append(rec)
    rec.estop(True)
    time.sleep(0.5)
    # and a second e-stop node that is not latched (volatile, best effort)
    rec.node.create_publisher(
        Bool, "estop", QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    )
    # Execute: a bridge whose e-stop subscription asks for the latched value, or has the
    # default QoS (best effort, volatile: it matches every publisher)
    options: dict[str, Any] = {"estop_qos": qos} if qos else {}
    with base.bridge(estop_topic="estop", **options) as bridge:
        deadline = time.monotonic() + 10
        while bridge.status.state != "estop" and time.monotonic() < deadline:
            time.sleep(0.05)
        # Assert
        assert bridge.status.state == "estop"
        with pytest.raises(EmergencyStopError):
            bridge.step(0.5, 0.0)
        rec.estop(False)
        rec.wait_for(lambda _: bridge.status.state == "ok")
        bridge.step(0.5, 0.0)
    # ... and the non-latched node drew a warning only from a subscription set to miss it
    # (the default's second, latched subscription is silent about it)
    assert ("incompatible" in caplog.text) == (qos is not None)


def test_bad_qos_and_ros_arguments_are_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"odom_qos: unknown QoS setting 'sometimes'"):
        Ros2Bridge(odom_qos="reliable,sometimes")
    with pytest.raises(ValueError, match="cmd_vel_type must be one of 'twist', 'twist_stamped'"):
        Ros2Bridge(cmd_vel_type="twist_mux")
    with pytest.raises(ValueError, match="estop_timeout needs estop_topic"):
        Ros2Bridge(estop_timeout=0.5)
    with pytest.raises(ValueError, match="estop_timeout must be a number of seconds >= 0"):
        Ros2Bridge(estop_topic="estop", estop_timeout=-1.0)
    with pytest.raises(ValueError, match="bad ROS arguments"):
        Ros2Bridge(ros_args=("-r", "not a remap"))
    with pytest.raises(ValueError, match=r"node parameters.*max_linear"):
        Ros2Bridge(ros_args=("-p", "max_linear:=-2.0"))


def test_ros_arguments_remap_and_set_parameters_like_any_node(
    base: Base, recorders: list[Recorder]
) -> None:
    # Prepare: options that point elsewhere, corrected by standard ROS arguments
    elsewhere = f"{base.namespace}_elsewhere"
    rec = Recorder(elsewhere)
    recorders.append(rec)
    args = ("-r", f"__ns:={base.namespace}", "-r", f"cmd_vel:={elsewhere}/cmd_vel",
            "-p", "max_linear:=0.8", "-p", "command_rate:=25")  # fmt: skip
    with base.bridge(heard=False, namespace="/nowhere", ros_args=args) as bridge:
        # Execute: drive, and ask the bridge's node for its parameters as `ros2 param` would
        bridge.step(5.0, 0.0)
        rec.wait_for(lambda r: any(c.linear > 0 for c in r.commands))
        client = rclpy.parameter_client.AsyncParameterClient(
            rec.node, f"{base.namespace}/fedrl_bridge"
        )
        assert client.wait_for_services(timeout_sec=10)
        future = client.get_parameters(["max_linear", "command_rate", "cmd_vel_type"])
        deadline = time.monotonic() + 10
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        values = [v for v in future.result().values]
        setting = client.set_parameters([rclpy.parameter.Parameter("max_linear", value=2.0)])
        while not setting.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        refused = not setting.result().results[0].successful
        namespace, limit = bridge.node_namespace, bridge.max_linear
    # Assert: the remapped namespace reached the base, the command went where it was
    # remapped, clipped to the parameter's limit; parameters are visible and read-only
    assert namespace == base.namespace
    assert max(c.linear for c in rec.commands) == pytest.approx(0.8)
    assert limit == pytest.approx(0.8)
    assert (values[0].double_value, values[1].integer_value) == (0.8, 25)
    assert values[2].string_value == "twist"
    assert refused


def test_fedclient_passes_ros_arguments_to_the_bridge(base: Base, tmp_path: Path) -> None:
    # Prepare: a robot file naming the wrong namespace; --ros-args names the right one
    config = tmp_path / "robot.toml"
    config.write_text(
        f'[robot]\nid = "ros-robot"\nout = "{tmp_path / "out"}"\n'
        "[train]\neval_episodes = 1\nmax_episode_steps = 8\n"
        "[learner]\nburn_in = 8\nbatch_size = 4\n"
        f"[task]\ncontrol_period = {PERIOD}\n"
        f'[bridge]\ntype = "ros2"\nnamespace = "/wrong"\nperiod = {PERIOD}\nodom_timeout = 5.0\n'
    )
    base.bridge().close()
    # Execute
    result = subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "train", "--config", str(config), "--episodes",
         "1", "--ros-args", "-r", f"__ns:={base.namespace}"],
        env=ENV, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    # Assert
    assert result.returncode == 0, result.stderr[-3000:]
    assert len((tmp_path / "out" / "train.jsonl").read_text().splitlines()) == 1


def test_laser_mounting_is_applied_to_the_ranges(tmp_path: Path) -> None:
    # Prepare: a laser 0.3 m ahead of the centre, turned a quarter left, at the centre of a 4 m
    # square: the true distance from the centre to every wall is 2 m
    base = Base(tmp_path, "--scan-mount", "0.3,0,1.5707963")
    try:
        common: dict[str, Any] = {"rays": 4, "scan_topic": "scan", "ray_length": 3.0}
        with base.bridge(**common) as unaware:
            wrong = unaware.step(0.0, 0.0).ranges
        with base.bridge(**common, scan_x=0.3, scan_yaw=math.pi / 2) as aware:
            right = aware.step(0.0, 0.0).ranges
    finally:
        base.stop()
    # Assert: with the mounting the ranges are the centre's; without it they are not
    assert right == pytest.approx((2.0, 2.0, 2.0, 2.0), abs=0.05)
    assert wrong is not None and max(abs(r - 2.0) for r in wrong) > 0.25


def test_scan_ranges_from_an_offset_laser() -> None:
    # a laser at (0.5, 0) facing backwards, seeing a wall 1.5 m behind it (2.0 behind the
    # centre) and nothing else
    scan = SimpleNamespace(
        angle_min=-math.pi, angle_increment=math.pi / 2, range_min=0.05, range_max=10.0,
        ranges=[math.inf, math.inf, 1.5, math.inf],  # beams at -pi, -pi/2, 0, pi/2
    )  # fmt: skip
    got = scan_ranges(scan, (math.pi, 0.0), limit=5.0, mount=(0.5, 0.0, math.pi))
    assert got == pytest.approx((1.0, 5.0))  # behind: 1.5 - 0.5; ahead: nothing within 5


def test_simulated_time_follows_the_clock_and_a_stopped_clock_stops_the_base(
    tmp_path: Path, recorders: list[Recorder]
) -> None:
    # Prepare: the PyBullet arena behind ROS 2, publishing its own clock, in lockstep
    base = Base(
        tmp_path, "--world", "pybullet", "--clock", "--clock-topic", "clock_sim",
        "--cmd-vel-type", "twist_stamped",
    )  # fmt: skip
    try:
        rec = Recorder(base.namespace, stamped=True)
        recorders.append(rec)
        clock = f"{base.namespace}/clock_sim"
        options: dict[str, Any] = {
            "use_sim_time": True,
            "clock_topic": clock,
            "cmd_vel_type": "twist_stamped",
        }
        with base.bridge(period=0.2, **options) as bridge:
            # Execute: 25 control periods of 0.2 simulated seconds
            states, wall = [], time.monotonic()
            for _ in range(25):
                states.append(bridge.step(0.3, 0.5))
            wall = time.monotonic() - wall
            # the simulator freezes: its clock stops
            os.kill(base.proc.pid, signal.SIGSTOP)
            stopped = time.monotonic()
            try:
                with pytest.raises(FeedbackLostError, match="clock_sim' stopped"):
                    bridge.step(0.3, 0.5)
                raised = time.monotonic() - stopped
                time.sleep(0.3)
                commands = rec.commands_between(stopped)
            finally:
                os.kill(base.proc.pid, signal.SIGCONT)
    finally:
        base.stop()
    # Assert: stamps are simulated time, one period apart, and passed faster than the wall
    gaps = [b.stamp - a.stamp for a, b in itertools.pairwise(states)]
    # (in lockstep: the world waits for each step, at real-time pace, so a step the bridge is
    # slow to send may start a few ticks late on a loaded machine)
    assert statistics.median(gaps) == pytest.approx(0.2, abs=1e-6), gaps
    assert all(g == pytest.approx(0.2, abs=0.1) for g in gaps), gaps
    simulated = states[-1].stamp - states[0].stamp
    # (a bridge that paced its steps by the wall clock would make this at most 1x; idle, the
    # lockstep world runs ~3.7x the wall here; the margin is for a loaded host)
    assert simulated > 1.25 * wall, (simulated, wall)
    # a stopped clock is lost feedback: a clear error once the clock has been silent for a
    # second (1.00 s here when idle), and zero (the last command; with the clock stopped, no
    # simulated time passes to re-send it). The bound is loose: the zero and the diagnostics
    # go out before the error is raised, and a DDS write towards a stopped process's
    # shared-memory port can block for Fast DDS's port health check (CI saw 3.1 s once)
    assert 0.95 < raised < 6.0
    assert commands and (commands[-1].linear, commands[-1].angular) == (0.0, 0.0)


def test_operators_see_the_bridge_and_the_robot_on_diagnostics(
    base: Base, recorders: list[Recorder]
) -> None:
    rec = Recorder(base.namespace)
    recorders.append(rec)
    with base.bridge(status_topic="status", status_period=0.2, estop_topic="estop") as bridge:
        bridge.annotate(round=3, model_version=7)
        rec.wait_for(lambda r: any(_value(s, "round") == "3" for s in r.statuses))
        rec.estop(True)
        rec.wait_for(lambda r: any(s.message == "emergency stop engaged" for s in r.statuses))
        rec.estop(False)
        rec.wait_for(lambda r: _value(r.statuses[-1], "state") == "ok")
    rec.wait_for(lambda r: _value(r.statuses[-1], "state") == "closed")
    # Assert: levels follow the state; the robot's facts are there
    by_state = {_value(s, "state"): s for s in rec.statuses}
    assert by_state["ok"].level == b"\x00" and by_state["estop"].level == b"\x01"
    assert by_state["closed"].level == b"\x03"
    assert _value(by_state["ok"], "model_version") == "7"
    assert by_state["ok"].hardware_id == base.namespace


def test_the_periodic_status_never_overtakes_a_change_on_its_way(
    base: Base, recorders: list[Recorder]
) -> None:
    # Prepare: a status listener of the operator's own that blocks on the first change, as a
    # slow display or log might: the changes after it wait on the bridge's status thread
    rec = Recorder(base.namespace)
    recorders.append(rec)
    entered, release = threading.Event(), threading.Event()

    def slow_display(status: Any) -> None:
        if not entered.is_set():
            entered.set()
            release.wait(3.0)

    with base.bridge(status_topic="status", status_period=0.1, estop_topic="estop") as bridge:
        rec.wait_for(lambda r: any(_value(s, "state") == "ok" for s in r.statuses))
        bridge.add_status_listener(slow_display)
        # Execute: estop, release, estop (the display blocks on the first); the periodic
        # status ticks meanwhile; then the display returns
        for engaged, state in ((True, "estop"), (False, "ok"), (True, "estop")):
            rec.estop(engaged)
            deadline = time.monotonic() + 5.0
            while bridge.status.state != state and time.monotonic() < deadline:
                time.sleep(0.005)
            assert bridge.status.state == state
        assert entered.wait(2.0)
        time.sleep(0.2)  # (the first estop, published before the display blocked, arrives)
        before = len(rec.statuses)
        time.sleep(0.5)  # (five periods of the status timer)
        during = len(rec.statuses) - before
        release.set()
        rec.wait_for(lambda r: len(_collapsed(r.statuses)) >= 4)
        time.sleep(0.3)
        seen = _collapsed(rec.statuses)
    # Assert: while "ok" and the second "estop" waited, nothing was published (before, the
    # timer published the status then every period, so subscribers saw the second estop
    # ahead of "ok": ok, estop, estop, ok, estop, the stop seemingly released after it was
    # engaged again); then the changes, in order
    assert during == 0, during
    assert seen == ["ok", "estop", "ok", "estop"], seen


def _collapsed(statuses: list[Any]) -> list[str]:
    """The states published, runs of the same one as one (the periodic ticks), "closed" out."""
    out: list[str] = []
    for s in statuses:
        state = _value(s, "state")
        if state and state != "closed" and (not out or out[-1] != state):
            out.append(state)
    return out


def _value(status: Any, key: str) -> str | None:
    return next((kv.value for kv in status.values if kv.key == key), None)


@pytest.fixture
def base(tmp_path: Path) -> Iterator[Base]:
    b = Base(tmp_path)
    yield b
    b.stop()


def test_a_strict_lockstep_world_waits_for_its_driver(tmp_path: Path) -> None:
    base = Base(
        tmp_path, "--world", "pybullet", "--clock", "--clock-topic", "clock_strict", "--strict",
        "--cmd-vel-type", "twist_stamped",
    )  # fmt: skip
    try:
        options: dict[str, Any] = {
            "use_sim_time": True,
            "clock_topic": f"{base.namespace}/clock_strict",
            "cmd_vel_type": "twist_stamped",
        }
        with base.bridge(period=0.2, **options) as bridge:
            for _ in range(3):
                bridge.step(0.3, 0.0)
            # Execute: the robot stops stepping (it trains, say) for a second of wall time
            before = bridge.state().stamp
            time.sleep(1.0)
            with bridge._cond:
                frozen = bridge._now() - before
            # an episode end halts the base: zero commands flow, and the world goes on
            bridge.halt()
            time.sleep(0.5)
            with bridge._cond:
                resumed = bridge._now() - before
            state = bridge.recover()  # a fresh measurement
    finally:
        base.stop()
    # Assert: nothing was simulated while nobody drove; zeros let the world run on, at rest
    assert frozen == pytest.approx(0.0, abs=0.05)
    assert resumed > 1.0
    assert abs(state.linear) < 0.02


def test_a_localisation_fix_keeps_poses_right_while_odometry_drifts(
    tmp_path: Path, recorders: list[Recorder]
) -> None:
    # Prepare: odometry that drifts badly (20% of distance, 0.2 rad of heading per metre) and a
    # localisation system publishing the true pose at 10 Hz
    base = Base(tmp_path, "--odom-drift", "0.2", "--pose-rate", "10")
    try:
        rec = Recorder(base.namespace)
        recorders.append(rec)
        rec.wait_for(lambda r: len(r.fixes) > 0, timeout=30)  # discovery can take seconds

        def drive(bridge: Ros2Bridge) -> float:
            """Metres between where the bridge says the base is and where it is, after a drive."""
            for _ in range(20):  # 1 m along an arc
                bridge.step(0.5, 0.3)
            bridge.halt()
            time.sleep(0.3)
            state = bridge.recover()  # a fresh measurement, at rest
            p = rec.fixes[-1].pose.pose.position
            return math.hypot(state.x - p.x, state.y - p.y)

        # Execute
        with base.bridge() as odometry_only:
            drifted = drive(odometry_only)
        with base.bridge(pose_topic="amcl_pose") as localised:
            time.sleep(0.5)  # a fix or two
            corrected = drive(localised)
    finally:
        base.stop()
    # Assert: without the fix the pose drifts off; with it, it stays within centimetres
    assert drifted > 0.1
    assert corrected < 0.03


def test_the_geofence_follows_the_poses_into_the_map_frame(
    base: Base, recorders: list[Recorder]
) -> None:
    # Prepare: a bridge with a 0.5 m geofence that first sees the base before any
    # localisation fix, so it takes the fence's centre in odometry's frame
    rec = Recorder(base.namespace)
    recorders.append(rec)
    fixes = rec.node.create_publisher(PoseWithCovarianceStamped, "amcl_pose", 10)
    with base.bridge(pose_topic="amcl_pose", max_distance=0.5) as bridge:
        start = bridge.state()
        # Execute: localisation's first fix puts the base 3 m, 2 m off in the map frame
        # (published until the bridge takes it, then no more: later fixes would pull the
        # driven base back there)
        fix = PoseWithCovarianceStamped()
        fix.pose.pose.position.x, fix.pose.pose.position.y = start.x + 3.0, start.y + 2.0
        fix.pose.pose.orientation.z = math.sin(start.yaw / 2)
        fix.pose.pose.orientation.w = math.cos(start.yaw / 2)
        deadline = time.monotonic() + 20
        moved = start
        while moved.x < start.x + 2.9:
            assert time.monotonic() < deadline, "the bridge never took the fix"
            fixes.publish(fix)
            moved = bridge.step(0.0, 0.0)  # (standing still: a fresh state)
        # ... the base drives on: first within its fence, then out of it
        inside = [bridge.step(0.3, 0.0) for _ in range(3)]
        with pytest.raises(GeofenceError) as out:
            for _ in range(30):
                bridge.step(0.3, 0.0)
    # Assert: the fence moved with the poses (no 3.6 m jump out of it), and still holds
    assert (moved.x - start.x, moved.y - start.y) == pytest.approx((3.0, 2.0), abs=0.05)
    assert len(inside) == 3
    away = float(str(out.value).split(" m from where it started")[0].rsplit(" ", 1)[-1])
    assert 0.5 < away < 0.6


def test_a_simulator_reset_that_sets_the_clock_back_stops_the_base(
    recorders: list[Recorder],
) -> None:
    # Prepare: a simulator of the test's own: every 10 ms of wall time it moves its clock
    # 10 ms on (or, once asked by ``resets``, back to 0) and publishes odometry stamped with
    # it, then the clock; ``at`` is its time
    rec = Recorder(f"/fedrl_reset_{os.getpid()}")
    recorders.append(rec)
    at, resets = [100.0], list[bool]()
    odom = rec.node.create_publisher(Odometry, "odom", 10)
    clock = rec.node.create_publisher(ClockMsg, "clock_reset", 10)

    def tick() -> None:  # (the reset is made here: the timer's thread alone moves the clock)
        at[0] = 0.0 if resets and resets.pop() else at[0] + 0.01
        sec, nanosec = divmod(round(at[0] * 1e9), 10**9)
        msg, now = Odometry(), ClockMsg()
        msg.header.stamp.sec = now.clock.sec = sec
        msg.header.stamp.nanosec = now.clock.nanosec = nanosec
        odom.publish(msg)
        clock.publish(now)

    rec.node.create_timer(0.01, tick)
    options: dict[str, Any] = {
        "use_sim_time": True,
        "clock_topic": f"{rec.node.get_namespace()}/clock_reset",
    }
    # (a 1 s period: the reset surely comes while the step drives, however loaded the host)
    with Ros2Bridge(namespace=rec.node.get_namespace(), period=1.0, **options) as bridge:
        bridge.state()
        rec.hears(bridge)
        bridge.step(0.5, 0.0)
        # Execute: the simulator resets to time 0 while a step drives
        errors: list[BaseException] = []

        def drive() -> None:
            try:
                bridge.step(0.4, 0.0)
            except Exception as exc:
                errors.append(exc)

        stepping = threading.Thread(target=drive)
        driving = time.monotonic()
        stepping.start()
        rec.wait_for(lambda r: any(c.linear == 0.4 for c in r.commands_between(driving)))
        resets.append(True)
        reset = time.monotonic()
        stepping.join(timeout=10)
        returned = time.monotonic() - reset
        zero_at = first_zero_after(rec, reset)
        # ... and the robot goes on: the next step runs on the new clock
        resuming = time.monotonic()
        after = bridge.step(0.3, 0.0)
    # Assert: the step ended at once with the reason, the base got zero within a few ticks,
    # and the next step ran (on the new clock's time)
    assert returned < 0.9 and len(errors) == 1
    assert isinstance(errors[0], FeedbackLostError) and "went back from 10" in str(errors[0])
    assert zero_at - reset < 0.3
    assert after.stamp < 5.0
    assert any(c.linear == 0.3 for c in rec.commands_between(resuming))
