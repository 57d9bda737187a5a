"""Motion safety of the dbc profile on a real python-can bus (the virtual interface, in one
process), beyond what every profile shares (test_can_profiles_safety.py): recovery from an
obstacle, an operator clearing a stuck base, error frames, a full transmit queue, Motion
counters. The stand-in's own command timeout is off, so whatever stops it is the bridge."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can
from can_rig import PERIOD, Rig, rig_on, stuck_in_a_gap, until

from bridges import BridgeError
from bridges.real_robot import default_dbc
from bridges.real_robot.dbc import DbcProfile, load_frames
from fedclient.task import NavigationEnv, TimeLimit


@pytest.fixture
def rig() -> Iterator[Rig]:
    with rig_on("dbc") as r:
        yield r


def test_recovery_backs_away_from_a_box_before_the_next_episode() -> None:
    # Prepare: the 'default' layout, the base 0.3 m short of its first box, facing it
    with (
        rig_on("dbc", layout="default", start=(0.2, 0.8, 0.0)) as rig,
        rig.bridge(layout="default") as bridge,
    ):
        env = TimeLimit(NavigationEnv(bridge, config={"control_period": PERIOD}), 30)
        env.reset(options={"target": (-1.5, -1.5)})
        outcome = None
        for _ in range(30):
            _, _, terminated, truncated, info = env.step(0)  # forward, into the box
            if terminated or truncated:
                outcome = info["outcome"]
                break
        hit_x = rig.base.state.x
        # Execute: the next episode's reset
        env.reset(options={"target": (-1.5, -1.5)})
        start = bridge.state()
        touching = rig.base.state.touching
        first = env.step(2)
        env.close()
    # Assert: it hit the box, backed 0.3 m away, turned a quarter away, and starts clear
    assert outcome == "collision"
    assert hit_x == pytest.approx(0.5, abs=1e-3)
    assert not touching and not start.collided
    assert start.x == pytest.approx(hit_x - 0.3, abs=0.06)
    assert abs(start.yaw) == pytest.approx(math.pi / 2, abs=0.15)
    assert not first[4]["collision"]


def test_a_stuck_base_waits_for_an_operator_and_goes_on_once_cleared() -> None:
    # Prepare: a base stuck in a gap that backing off cannot get it out of
    with stuck_in_a_gap("dbc") as (rig, bridge, statuses):
        assert rig.base.state.touching
        done = threading.Event()
        result: list[Any] = []

        def recover() -> None:
            result.append(bridge.recover())
            done.set()

        worker = threading.Thread(target=recover)
        worker.start()
        deadline = time.monotonic() + 30
        while not any(s.state == "operator_needed" for s in statuses):
            assert time.monotonic() < deadline and worker.is_alive(), statuses
            time.sleep(0.05)
        asked = time.monotonic()
        waiting_done = done.wait(0.5)
        # Execute: an operator carries the robot to the middle of the room
        rig.base.place(0.0, 0.0, 0.0)
        worker.join(timeout=10)
        commands_while_asking = rig.since(asked, asked + 0.5)
    # Assert: it asked, held the base still while asking, and went on once the base was clear
    assert not waiting_done
    assert commands_while_asking and all(v == w == 0.0 for _, v, w in commands_while_asking)
    assert result and (result[0].x, result[0].y) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert statuses[-1].state == "ok"
    assert "cannot get clear after 3 attempts" in next(
        s.detail for s in statuses if s.state == "operator_needed"
    )


def test_single_error_frames_are_counted_a_burst_is_a_fault(rig: Rig) -> None:
    watcher = can.Bus(interface="virtual", channel=rig.channel)
    crtl = can.Message(arbitration_id=0x04, is_error_frame=True, data=bytes([0, 0x04, 0, 0]))
    try:
        with rig.bridge(max_error_frames=3) as bridge:
            bridge.step(0.2, 0.0)
            # Execute: one controller warning (SocketCAN class 0x04): counted, driving goes on
            # (each wait is for the bridge's receive thread, bounded)
            watcher.send(crtl)
            assert until(lambda: bridge.error_frames >= 1)
            bridge.step(0.2, 0.0)
            one = (bridge.error_frames, bridge.status.state)
            # then three more within a second: four, more than max_error_frames
            for _ in range(3):
                watcher.send(crtl)
            assert until(lambda: bridge.error_frames >= 4)
            with pytest.raises(BridgeError, match=r"4 error frames within one second"):
                bridge.step(0.2, 0.0)
    finally:
        watcher.shutdown()
    assert one == (1, "ok")


def test_a_full_transmit_queue_stops_and_fails_the_step(rig: Rig) -> None:
    # Prepare: a node on the bus whose receive queue holds one frame and is never read, so
    # the bridge's next send cannot be delivered (python-can: CanOperationError)
    with rig.bridge() as bridge:
        bridge.step(0.3, 0.0)
        stuck = can.Bus(interface="virtual", channel=rig.channel, rx_queue_size=1)
        try:
            hit = time.monotonic()
            with pytest.raises(BridgeError, match=r"cannot send frame 0x101 .*full transmit queue"):
                for _ in range(3):
                    bridge.step(0.3, 0.0)
            zero_at = rig.first_zero_after(hit)
            status = bridge.status
        finally:
            stuck.shutdown()
    # Assert: the base (whose queue is fine) got zero at once
    assert zero_at - hit <= 0.2
    assert status.state == "fault"


def test_a_motion_counter_that_repeats_is_rejected_one_that_skips_is_counted(rig: Rig) -> None:
    odometry = _Odometry(rig)
    try:
        with rig.bridge() as bridge:
            odometry.pair(10, 9.0)
            first = bridge.state()
            odometry.pair(10, 9.0)  # a repeat: stale
            odometry.pair(13, 9.0)  # 11 and 12 lost
            counts = odometry.counts(bridge)
    finally:
        odometry.bus.shutdown()
    assert first.x == 9.0  # (the test's frame, not the stopped stand-in's)
    assert counts == (1, 1)


class _Odometry:
    """Pose + Motion pairs sent on the rig's bus as a base would (the stand-in stopped)."""

    def __init__(self, rig: Rig) -> None:
        rig.base.stop()  # only the frames of the test from now on
        self.bus = can.Bus(interface="virtual", channel=rig.channel)
        self.pose, self.motion = load_frames(default_dbc(), "Command", "Pose", "Motion")[1:]
        self.marks = 0

    def pair(self, counter: int, x: float) -> None:
        for frame, values in (
            (self.pose, {"x": x, "y": 0.0}),
            (self.motion, {"yaw": 0.0, "linear": 0.0, "angular": 0.0, "contact": 0,
                           "counter": counter}),
        ):  # fmt: skip
            self.bus.send(can.Message(arbitration_id=frame.frame_id, is_extended_id=False,
                                      data=frame.encode(values)))  # fmt: skip

    def counts(self, bridge: Any) -> tuple[int, int]:
        """(frames rejected, Motion counter gaps) once the bridge handled every frame sent so
        far: its receive thread takes frames in order, so once it counted an error frame (a
        controller warning) sent after them, it handled them all."""
        self.marks += 1
        self.bus.send(can.Message(arbitration_id=0x04, is_error_frame=True, data=bytes(8)))
        assert until(lambda: bridge.error_frames == self.marks)
        profile = bridge.profile
        assert isinstance(profile, DbcProfile)
        return bridge.frames_rejected, profile.counter_gaps


def test_a_motion_counter_that_goes_back_is_rejected(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")
    odometry = _Odometry(rig)
    try:
        with rig.bridge() as bridge:
            odometry.pair(10, 1.0)
            odometry.pair(11, 1.1)
            odometry.pair(10, 1.2)  # back: an old frame, out of order
            odometry.pair(11, 1.3)  # then 10, 11 again: a replay
            odometry.pair(12, 1.4)  # the next one
            counts = odometry.counts(bridge)
    finally:
        odometry.bus.shutdown()
    assert counts == (2, 0)
    assert "Motion counter 10 is behind the last accepted one, 11" in caplog.text
    assert "Motion counter 11 repeats the last accepted one" in caplog.text


def test_motion_counters_wrap_and_half_a_cycle_ahead_is_the_limit(rig: Rig) -> None:
    odometry = _Odometry(rig)
    try:
        with rig.bridge() as bridge:
            for counter in (254, 255, 0, 1):  # through the wrap
                odometry.pair(counter, 1.0)
            through_wrap = odometry.counts(bridge)
            odometry.pair(129, 1.0)  # 128 = 2**(8-1) ahead of 1: taken, 127 frames lost
            odometry.pair(2, 1.0)  # 129 ahead of 129, that is 127 behind: rejected
            odometry.pair(130, 1.0)
            counts = odometry.counts(bridge)
    finally:
        odometry.bus.shutdown()
    assert through_wrap == (0, 0)
    assert counts == (1, 1)
