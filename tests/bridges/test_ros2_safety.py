"""Motion safety over real DDS: the ros2 bridge owns the base's command stream.

Every stand-in base here runs in its own process with its own command timeout switched off
(``--cmd-timeout 0``: it would drive on forever on its last command), so whatever stops it is
the bridge. A recorder node in the test's process sees the commands as they cross DDS.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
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
from typing import Any

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry
from ros_helpers import ENV, PERIOD, Base, Recorder, first_zero_after
from std_msgs.msg import Bool

from bridges import (
    BridgeStatus,
    EmergencyStopError,
    FeedbackLostError,
    GeofenceError,
    RecoveryError,
)
from bridges.ros2 import Ros2Bridge
from fedclient.learner.ddqn import DQNAgent, DQNConfig
from fedclient.task import NavigationEnv, TimeLimit

HALT_LATENCY = 0.6 * PERIOD
"""A halt reaches the base well within a period (DDS on loopback takes about a millisecond);
zero arriving only after a whole period would be the idle lease, not the halt."""


def _zero(c: Any) -> bool:
    return bool(c.linear == 0.0 and c.angular == 0.0)


def _kept_up(commands: list[Any], start: float, end: float, rate: float = 20.0) -> bool:
    """Whether ``commands``, those that arrived from ``start`` to ``end``, show the bridge's
    command stream (``rate``, its default 20 Hz) going on: at least half of its count (a
    loaded host wakes the stream late, and a late wake sends late, not twice; with a base
    frozen, a third of a second can pass without one), so a fixed count over a short window
    flaked."""
    return len(commands) >= 0.5 * rate * (end - start)


@pytest.fixture
def recorder_for() -> Iterator[Any]:
    made: list[Recorder] = []

    def make(base: Base) -> Recorder:
        made.append(Recorder(base.namespace))
        made[-1].wait_for(lambda r: len(r.odometry) >= 3, timeout=30)  # discovery is done
        return made[-1]

    yield make
    for r in made:
        r.close()


@pytest.fixture
def blind_base(tmp_path: Path) -> Iterator[Base]:
    """A base 0.3 m from touching the +x wall of a 4 m square, its own timeout off."""
    b = Base(tmp_path, "--cmd-timeout", "0", "--start", "1.5,0,0")
    yield b
    b.stop()


def _task(bridge: Ros2Bridge, max_steps: int = 5, **config: Any) -> TimeLimit:
    """The navigation task on ``bridge`` (left open), limited to ``max_steps`` per episode."""
    env = NavigationEnv(bridge, config={"control_period": PERIOD, **config}, owns_bridge=False)
    return TimeLimit(env, max_steps)


def test_command_stream_rate_and_zero_when_nobody_drives(
    blind_base: Base, recorder_for: Any
) -> None:
    rec = recorder_for(blind_base)
    with blind_base.bridge(command_rate=20.0) as bridge:
        rec.wait_for(lambda r: len(r.commands) >= 5)
        # Execute: drive away from the wall for a second, then stop stepping
        started = time.monotonic()
        for _ in range(10):
            bridge.step(-0.3, 0.0)
        stopped_stepping = time.monotonic()
        time.sleep(1.5)
        zero_at = first_zero_after(rec, stopped_stepping)
    # Assert: while driving and while idle the command went out at 20 Hz (a step lasts 0.1 s)
    for start, end in ((started + 0.05, stopped_stepping), (zero_at, zero_at + 1.3)):
        window = rec.commands_between(start, end)
        gaps = [b.t - a.t for a, b in itertools.pairwise(window)]
        assert statistics.median(gaps) == pytest.approx(1 / 20, rel=0.25)
    driving = rec.commands_between(started + 0.05, stopped_stepping)
    assert all(c.linear == -0.3 for c in driving)
    # zero within one control period of the last step (plus delivery), and zero from then on
    assert zero_at - stopped_stepping <= PERIOD + 0.05
    assert all(_zero(c) for c in rec.commands_between(zero_at))
    # the base really stopped, although its own timeout is off
    odom = rec.odometry_since(zero_at + 0.1)
    assert odom and max(abs(o[3]) for o in odom) == 0.0
    assert max(o[1] for o in odom) - min(o[1] for o in odom) < 1e-9


def test_closing_a_bridge_while_the_base_drives_leaves_it_stopped(
    blind_base: Base, recorder_for: Any
) -> None:
    # The bridge's participant publishes asynchronously (publish() only queues): a close that
    # destroyed it at once could drop the last zero, and the base, its own timeout off, turned
    # on (seen 1 close in ~90 with the status topic off). Closes alternate with and without it.
    rec = recorder_for(blind_base)
    for i in range(6):
        turn = 0.5 if i % 2 else -0.5  # (in place: the wall 0.3 m away is never reached)
        with blind_base.bridge(status_topic="" if i % 2 else "/diagnostics") as bridge:
            started = time.monotonic()
            while not any(c.angular == turn for c in rec.commands_between(started)):
                assert time.monotonic() - started < 30, "the recorder never heard the bridge"
                bridge.step(0.0, turn)  # (until this bridge's commands reach the recorder)
            bridge.step(0.0, turn)
            closing = time.monotonic()
        # Assert: the last command the base got, right after the close, is a zero
        time.sleep(0.4)
        commands = rec.commands_between(started)
        assert _zero(commands[-1]), (i, commands[-3:])
        assert any(_zero(c) for c in rec.commands_between(closing)), i


def test_zero_at_every_episode_end_and_no_episode_starts_in_contact(
    blind_base: Base, recorder_for: Any
) -> None:
    rec = recorder_for(blind_base)
    with blind_base.bridge(contact_topic="contact", rays=8, scan_topic="scan") as bridge:
        rec.hears(bridge)
        env = _task(bridge, range_rays=8, max_steps=20)
        ends: list[tuple[str, float]] = []

        def episode(target: tuple[float, float], action: int) -> tuple[Any, dict[str, Any]]:
            env.reset(options={"target": target})
            start = bridge.state()
            while True:
                _, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    ends.append((info["outcome"], time.monotonic()))
                    return start, info

        # Execute: forward into the +x wall (collision) ...
        _, first = episode((-1.5, -1.5), 0)
        # ... then an episode that must start clear of it: turning in place until the limit
        start_state, second = episode((-1.5, 1.5), 1)
        # ... then straight at a target 0.5 m ahead (goal)
        s = bridge.state()
        _, third = episode((s.x + 0.5 * math.cos(s.yaw), s.y + 0.5 * math.sin(s.yaw)), 0)
        time.sleep(0.3)
        env.close()
    # Assert: the outcomes, and a zero command right after each end, then only zeros until the
    # next episode's first command (or the recovery's)
    assert (first["outcome"], second["outcome"], third["outcome"]) == (
        "collision",
        "timeout",
        "goal",
    )
    for outcome, ended in ends:
        assert first_zero_after(rec, ended) - ended <= HALT_LATENCY, outcome
    # the recovery backed away from the wall and turned: the next episode started clear
    assert not start_state.collided
    assert start_state.x < 1.8 - 0.2
    assert abs(start_state.yaw) > 1.0  # turned away from the wall
    recovery = rec.commands_between(ends[0][1], ends[0][1] + 10)
    assert any(c.linear < 0 for c in recovery)
    assert not any(o["collision"] for o in (second, third))


def test_lost_odometry_stops_the_base_and_truncates_the_episode(
    blind_base: Base, recorder_for: Any
) -> None:
    rec = recorder_for(blind_base)
    with blind_base.bridge(odom_timeout=0.3) as bridge:
        rec.hears(bridge)
        env = _task(bridge, max_steps=50)
        env.reset(options={"target": (-1.5, -1.5)})
        env.step(1)  # turning in place: the base is driven
        # Execute: the base's driver freezes (no more odometry) in the middle of the episode
        os.kill(blind_base.proc.pid, signal.SIGSTOP)
        frozen = time.monotonic()
        try:
            results = []
            for _ in range(3):
                results.append(env.step(1))
                if results[-1][3]:
                    break
            outcomes = [r[4].get("interruption") for r in results if r[3]]
            time.sleep(1.0)  # the driver stays frozen a while longer
        finally:
            thawed = time.monotonic()
            os.kill(blind_base.proc.pid, signal.SIGCONT)
        # (the zero after the last driving command: on a loaded host the next step can start
        # after the last one's lease ran out, and its zero then comes before a step that
        # rightly drives on a sample sent just before the freeze)
        driving = [c.t for c in rec.commands_between(frozen, thawed) if not _zero(c)]
        zero_at = first_zero_after(rec, max([frozen, *driving]))
        # and once the driver is back, the next episode starts normally
        env.reset(options={"target": (-1.5, -1.5)})
        assert not env.step(1)[3]
        env.close()
    # Assert: truncated for lost feedback, zero within odom_timeout of the last odometry (a
    # sample sent just before the freeze but delivered after the step began counts as fresh:
    # the bridge ages odometry by its arrival, so the first or the second step ends it)
    last_odometry = max([frozen] + [t for t, *_ in rec.odometry if t < thawed])
    assert outcomes and outcomes[0] == "feedback_lost"
    assert results[-1][3] and results[-1][4]["outcome"] == "interrupted" and len(results) <= 2
    assert zero_at - last_odometry <= 0.3 + 0.05 + 0.1  # odom_timeout + check interval + slack
    while_frozen = rec.commands_between(zero_at, thawed)
    assert _kept_up(while_frozen, zero_at, thawed) and all(_zero(c) for c in while_frozen)


@pytest.mark.parametrize("replay", ["repeat", "loop"])
def test_odometry_that_is_old_data_sent_again_stops_the_base(
    replay: str, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a driver of the test's own that publishes odometry at 50 Hz, stamped now; or
    # (``mode``) sending old messages again: its last one (a driver that lost its hardware),
    # or its last five in a loop (a relay replaying a cache); or unstamped (a driver that
    # stamps nothing)
    caplog.set_level(logging.WARNING, logger="bridges")
    rec = Recorder(f"/fedrl_replay_{os.getpid()}")
    mode = ["fresh"]
    sent: list[Odometry] = []
    replays = itertools.count()

    def publish() -> None:
        if mode[0] == "fresh" or mode[0] == "unstamped":
            msg = Odometry()
            if mode[0] == "fresh":
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 10**9)
            sent.append(msg)
        elif mode[0] == "repeat":
            msg = sent[-1]
        else:
            msg = sent[-5 + next(replays) % 5]
        odom.publish(msg)

    odom = rec.node.create_publisher(Odometry, "odom", 10)
    rec.node.create_timer(0.02, publish)
    try:
        with Ros2Bridge(namespace=rec.node.get_namespace(), period=PERIOD, odom_timeout=0.3) as b:
            b.state()
            rec.hears(b)
            b.step(0.3, 0.0)
            # Execute: the driver starts sending old messages while the base is driven
            mode[0] = replay
            replaying = time.monotonic()
            errors = []
            for _ in range(4):
                try:
                    b.step(0.3, 0.0)
                except FeedbackLostError as exc:
                    errors.append(str(exc))
                    break
            zero_at = first_zero_after(rec, replaying)
            time.sleep(1.0)
            replayed = time.monotonic()
            while_replaying = rec.commands_between(zero_at, replayed)
            dropped = b.odometry_repeats
            # ... then it stamps nothing at all: taken as it comes, the base drives again
            mode[0] = "unstamped"
            time.sleep(0.1)
            unstamped_from = time.monotonic()
            unstamped = [b.step(0.3, 0.0) for _ in range(int(0.6 / PERIOD) + 1)]
    finally:
        rec.close()
    # Assert: the step failed saying why, and the base got zero within odom_timeout (+ the
    # stream's check interval + slack); the old messages were dropped, not taken as fresh
    assert errors, "the base drove on over old odometry sent again"
    assert "are no newer" in errors[0] and "sending old data again" in errors[0]
    assert zero_at - replaying <= 0.3 + 0.05 + 0.15
    assert _kept_up(while_replaying, zero_at, replayed)
    assert all(_zero(c) for c in while_replaying)
    assert dropped >= 0.5 / 0.02 * 0.8
    assert "no newer than the message before" in caplog.text
    assert len(unstamped) > 0.6 / PERIOD
    assert any(c.linear == 0.3 for c in rec.commands_between(unstamped_from))


def test_a_lockstep_simulator_waiting_on_its_paused_clock_is_not_old_data(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a simulator in strict lockstep: while nobody drives it re-publishes its state
    # with the same stamp, on a clock that stands still
    caplog.set_level(logging.WARNING, logger="bridges")
    base = Base(tmp_path, "--clock", "--clock-topic", "clock_sim", "--strict")
    try:
        options: dict[str, Any] = {
            "use_sim_time": True,
            "clock_topic": f"{base.namespace}/clock_sim",
        }
        with base.bridge(**options) as bridge:
            first = bridge.step(0.3, 0.0)
            # Execute: the robot "trains" for a second of wall time, then drives again
            time.sleep(1.0)
            second = bridge.step(0.3, 0.0)
            repeats = bridge.odometry_repeats
    finally:
        base.stop()
    # Assert: the waiting world's messages passed, and the step after the pause ran on
    assert repeats == 0 and "no newer than" not in caplog.text
    assert second.stamp > first.stamp


def test_emergency_stop_holds_the_base_and_the_next_episode_waits_for_release(
    blind_base: Base, recorder_for: Any
) -> None:
    rec = recorder_for(blind_base)
    with blind_base.bridge(estop_topic="estop") as bridge:
        rec.hears(bridge)
        rec.estop_heard()
        statuses: list[BridgeStatus] = []
        bridge.add_status_listener(statuses.append)
        env = _task(bridge, max_steps=100)
        env.reset(options={"target": (-1.5, -1.5)})
        env.step(1)
        # Execute: the operator presses the e-stop while the robot drives
        rec.estop(True)
        pressed = time.monotonic()
        results = []
        for _ in range(10):
            results.append(env.step(1))
            if results[-1][3]:
                break
        zero_at = first_zero_after(rec, pressed)
        # the next episode must wait for the release
        started = threading.Event()

        def next_episode() -> None:
            env.reset(options={"target": (-1.5, -1.5)})
            started.set()

        waiter = threading.Thread(target=next_episode)
        waiter.start()
        held = not started.wait(1.0)
        held_commands = rec.commands_between(zero_at, time.monotonic())
        rec.estop(False)
        waiter.join(timeout=10)
        env.close()
    # Assert: truncated with the reason, zero at once, zero while engaged, episode held
    assert results[-1][3] and results[-1][4]["interruption"] == "estop"
    assert len(results) <= 2  # the step in progress ended, at most one more was tried
    assert zero_at - pressed <= PERIOD
    assert held_commands and all(_zero(c) for c in held_commands)
    assert held and started.is_set()
    assert "estop" in [s.state for s in statuses] and statuses[-1].state == "ok"


def test_a_wireless_estop_that_falls_silent_holds_the_base(
    tmp_path: Path, recorder_for: Any
) -> None:
    # Prepare: a wireless e-stop that says "released" at 20 Hz (``sending``), and a bridge
    # that counts 0.3 s of silence from it as engaged
    base = Base(tmp_path, "--cmd-timeout", "0")
    try:
        rec = recorder_for(base)
        sending = [True]
        estop = rec.node.create_publisher(Bool, "estop_radio", 10)
        rec.node.create_timer(0.05, lambda: sending[0] and estop.publish(Bool(data=False)))
        with base.bridge(estop_topic="estop_radio", estop_timeout=0.3) as bridge:
            rec.hears(bridge)
            # (discovery can take longer than estop_timeout under load: the bridge then
            # rightly holds the base until the radio's first message reaches it)
            rec.wait_for(lambda _: estop.get_subscription_count() >= 1)
            time.sleep(0.1)  # (two of its messages: any hold from before is released)
            rec.wait_for(lambda _: bridge.status.state == "ok")
            bridge.step(0.3, 0.0)
            # Execute: its radio link drops while the base drives
            sending[0] = False
            dropped = time.monotonic()
            errors = []
            for _ in range(10):
                try:
                    bridge.step(0.3, 0.0)
                except EmergencyStopError as exc:
                    errors.append(str(exc))
                    break
            zero_at = first_zero_after(rec, dropped)
            rec.wait_for(lambda _: bridge.status.state == "estop")  # (set just after the zero)
            held = bridge.status
            time.sleep(0.3)
            while_silent = rec.commands_between(zero_at)
            # ... and comes back: released by its next message
            sending[0] = True
            deadline = time.monotonic() + 5
            while bridge.status.state != "ok" and time.monotonic() < deadline:
                time.sleep(0.02)
            after = bridge.step(0.3, 0.0)
    finally:
        base.stop()
    # Assert: held as engaged after estop_timeout from its last message (sent up to one
    # period, 0.05 s, before the drop) + the check's period + slack; zero on the wire
    # meanwhile, the reason on the operator status; driving again once it speaks
    assert errors, "the base drove on while the e-stop was silent"
    assert 0.3 - 0.05 <= zero_at - dropped <= 0.3 + 0.05 + 0.3
    assert held.state == "estop" and "estop_timeout=0.3 s" in held.detail
    assert while_silent and all(_zero(c) for c in while_silent)
    assert after is not None and bridge.status.state != "estop"


def test_geofence_stops_the_base_and_recovery_brings_it_back(
    tmp_path: Path, recorder_for: Any
) -> None:
    base = Base(tmp_path, "--cmd-timeout", "0")
    rec = recorder_for(base)
    try:
        with base.bridge(max_distance=0.4) as bridge:
            rec.hears(bridge)
            env = _task(bridge, max_steps=100)
            env.reset(options={"target": (-1.5, -1.5)})
            results = []
            for _ in range(30):
                results.append(env.step(0))  # forward, away from the start
                if results[-1][3]:
                    break
            left = time.monotonic()
            zero_at = first_zero_after(rec, left)
            env.reset(options={"target": (-1.5, -1.5)})
            back = bridge.state()
            env.close()
    finally:
        base.stop()
    # Assert: interrupted by the fence just past 0.4 m, stopped, and back inside after reset
    assert results[-1][4]["interruption"] == "geofence"
    # (observation[0] is x as float32: a pose just past 0.4 m can read as 0.4 exactly)
    assert 0.4 - 1e-6 < results[-1][0][0] <= 0.4 + 0.5 * PERIOD + 0.05
    assert zero_at - left <= HALT_LATENCY
    assert math.hypot(back.x, back.y) < 0.4


def test_the_drive_back_into_the_geofence_stops_short_of_an_obstacle(
    tmp_path: Path, recorder_for: Any
) -> None:
    # Prepare: the 'default' layout's box at x 0.7..1.1, y 0.6..1.0; the base (radius 0.2 m)
    # starts at (-0.6, 0.3) facing +x, where the geofence is centred, 2.106 m wide
    base = Base(
        tmp_path, "--layout", "default", "--start=-0.6,0.3,0", "--cmd-timeout", "0"
    )  # fmt: skip
    try:
        rec = recorder_for(base)
        touched: list[bool] = []
        rec.node.create_subscription(Bool, "contact", lambda m: touched.append(m.data), 50)
        options: dict[str, Any] = {
            "scan_topic": "scan", "rays": 36, "ray_length": 2.0, "max_distance": 2.106,
            "recovery_attempts": 1, "operator_wait": 0.5,
        }  # fmt: skip
        with base.bridge(**options) as bridge:
            # below the box to x = 1.45, a quarter turn left, then up its right side until the
            # geofence stops the base at about (1.45, 0.78): the box now lies between the base
            # and the fence's centre, and the straight way back runs into it
            state = bridge.state()
            while state.x < 1.45:
                state = bridge.step(min(0.5, (1.45 - state.x) / PERIOD + 0.01), 0.0)
            while state.yaw < math.pi / 2 - 0.01:
                state = bridge.step(0.0, min(1.0, (math.pi / 2 - state.yaw) / PERIOD))
            with pytest.raises(GeofenceError):
                for _ in range(40):
                    state = bridge.step(0.2, 0.0)
            out = bridge.state()
            # Execute: recovery faces the fence's centre and drives back in
            with contextlib.suppress(RecoveryError):
                bridge.recover()
            end = bridge.state()
    finally:
        base.stop()
    # Assert: it turned and drove towards the centre, and stopped before the box instead of
    # on its bumper
    assert out.x == pytest.approx(1.45, abs=0.03) and out.y == pytest.approx(0.78, abs=0.05)
    assert end.x < out.x - 0.02
    assert not any(touched), f"the base ran into the box (stopped at {end.x:.2f}, {end.y:.2f})"
    assert end.x > 1.1 + 0.2


def test_a_base_that_cannot_get_clear_asks_for_an_operator(
    tmp_path: Path, recorder_for: Any
) -> None:
    # Prepare: a 1 m box, and a bridge that thinks the base is 0.5 m wide: never clear
    base = Base(tmp_path, "--cmd-timeout", "0", "--arena-size", "1.0")
    rec = recorder_for(base)
    try:
        with base.bridge(
            rays=8,
            scan_topic="scan",
            robot_radius=0.5,
            recovery_attempts=1,
            recovery_distance=0.1,
            recovery_speed=0.2,
            operator_wait=1.0,
        ) as bridge:
            rec.hears(bridge)
            statuses: list[BridgeStatus] = []
            bridge.add_status_listener(statuses.append)
            # Execute
            with pytest.raises(RecoveryError, match="gave up waiting for an operator"):
                bridge.recover()
            gave_up = time.monotonic()
            time.sleep(0.3)
    finally:
        base.stop()
    # Assert: it said so, and left the base commanded to zero
    assert "operator_needed" in [s.state for s in statuses]
    assert "an operator must move it clear" in next(
        s.detail for s in statuses if s.state == "operator_needed"
    )
    after = rec.commands_between(gave_up)
    assert after and all(_zero(c) for c in after)


def test_an_operator_who_carries_the_base_clear_lets_the_robot_go_on(
    tmp_path: Path, recorder_for: Any
) -> None:
    # Prepare: a base in a corner that one short back-off cannot clear, and a stand-in that
    # plays the site operator half a second after the bridge asks for one
    base = Base(tmp_path, "--cmd-timeout", "0", "--start", "1.78,1.78,0.785", "--operator", "0.5")
    rec = recorder_for(base)
    try:
        with base.bridge(
            rays=8,
            scan_topic="scan",
            status_topic="status",
            robot_radius=0.3,
            recovery_attempts=1,
            recovery_distance=0.02,
            recovery_speed=0.2,
            operator_wait=20.0,
        ) as bridge:
            rec.hears(bridge)
            statuses: list[BridgeStatus] = []
            bridge.add_status_listener(statuses.append)
            # Execute
            state = bridge.recover()
    finally:
        base.stop()
    # Assert: it asked, the operator came, and the base stands clear of both walls
    states = [s.state for s in statuses]
    assert "operator_needed" in states and states[-1] == "ok", states
    assert state.ranges is not None and min(state.ranges) >= 0.35
    assert max(abs(state.x), abs(state.y)) < 2.0 - 0.35
    assert "operator carried the base" in base.log.read_text()


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_fedclient_stops_the_base(
    blind_base: Base, recorder_for: Any, tmp_path: Path, sig: int, code: int
) -> None:
    # Prepare: a robot training on the blind base
    rec = recorder_for(blind_base)
    config = tmp_path / "robot.toml"
    config.write_text(
        f'[robot]\nid = "ros-robot"\nout = "{tmp_path / "out"}"\n'
        f"[train]\nmax_episode_steps = 400\n[task]\ncontrol_period = {PERIOD}\n"
        f'[bridge]\ntype = "ros2"\nnamespace = "{blind_base.namespace}"\nperiod = {PERIOD}\n'
        "odom_timeout = 5.0\n"
    )
    blind_base.bridge().close()
    robot = subprocess.Popen(
        [sys.executable, "-m", "fedclient.cli", "train", "--config", str(config)],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        rec.wait_for(lambda r: any(not _zero(c) for c in r.commands), timeout=60)
        # Execute
        robot.send_signal(sig)
        sent = time.monotonic()
        _, err = robot.communicate(timeout=30)
    finally:
        if robot.poll() is None:
            robot.kill()
    time.sleep(0.3)
    # Assert: the robot's last word to the base was zero, and the base stands still
    assert robot.returncode == code, err.decode()[-2000:]
    last = rec.commands_between(sent)
    assert last and _zero(last[-1])
    odom = rec.odometry_since(time.monotonic() - 0.2)
    assert odom and all(o[3] == 0.0 for o in odom)


@pytest.mark.asyncio
async def test_a_robot_waiting_for_a_round_that_cannot_close_keeps_its_base_still(
    blind_base: Base, recorder_for: Any, tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: a server whose round needs two robots; only this one comes
    rec = recorder_for(blind_base)
    async with server_factory(rounds=2, min_clients=2, round_deadline=1.0) as srv:
        # the operator's part: the initial model (the robot's network) and the robot's token
        await srv.publish_initial(DQNAgent((7,), 3, DQNConfig()).get_weights())
        config = tmp_path / "robot.toml"
        config.write_text(
            f'[robot]\nid = "waiting-robot"\nout = "{tmp_path / "out"}"\n'
            f'[server]\naddress = "{srv.target}"\n'
            f'token_file = "{srv.token_file("waiting-robot")}"\n'
            "[train]\nepisodes_per_round = 2\neval_episodes = 1\nmax_episode_steps = 10\n"
            f"[task]\ncontrol_period = {PERIOD}\n"
            f'[bridge]\ntype = "ros2"\nnamespace = "{blind_base.namespace}"\n'
            f'period = {PERIOD}\nodom_timeout = 5.0\nstatus_topic = "status"\n'
        )
        robot = subprocess.Popen(
            [sys.executable, "-m", "fedclient.cli", "run", "--config", str(config)],
            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            # Execute: the robot trains its round, pushes, then waits for a version that the
            # server cannot produce
            deadline = time.monotonic() + 120
            while srv.coordinator.status().pending_updates < 1:
                assert robot.poll() is None, robot.stderr.read().decode()[-2000:]  # type: ignore[union-attr]
                assert time.monotonic() < deadline, "the robot never pushed"
                await asyncio.sleep(0.05)
            pushed = time.monotonic()
            await asyncio.sleep(3.0)
            still_waiting = robot.poll() is None and srv.coordinator.version == 0
        finally:
            robot.terminate()
            robot.wait(timeout=30)
    # Assert: zero within one command interval of the last driving command (the episode's end
    # halted the base), and nothing but zero during the whole wait
    assert still_waiting
    driving = [c for c in rec.commands_between(0.0, pushed) if not _zero(c)]
    assert driving, "the robot never drove"
    zero_at = first_zero_after(rec, driving[-1].t)
    assert zero_at - driving[-1].t <= 1 / 20 + 0.05
    waiting = rec.commands_between(pushed, pushed + 3.0)
    assert _kept_up(waiting, pushed, pushed + 3.0) and all(_zero(c) for c in waiting)
    odom = rec.odometry_since(pushed)
    assert odom and all(o[3] == 0.0 for o in odom)
    # and operators saw why on the robot's status: its round, waiting for the server
    waiting_status = [
        s for s in rec.statuses if _value(s, "federation") == "waiting for the server"
    ]
    assert waiting_status and _value(waiting_status[-1], "round") == "1"
    assert _value(waiting_status[-1], "episode") == "2"


def _value(status: Any, key: str) -> str | None:
    return next((kv.value for kv in status.values if kv.key == key), None)
