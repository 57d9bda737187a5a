"""Odometry by integration (bridges.real_robot.odometry): counters that wrap, arcs, and a
differential-drive base integrated from its wheels, against values worked out by hand."""

from __future__ import annotations

import math

import pytest

from bridges.geometry import Pose2D
from bridges.real_robot.odometry import (
    Counter,
    WheelOdometry,
    advance,
    body_twist,
    counter_delta,
    wheel_speeds,
)


def test_counter_delta_takes_the_short_way_round() -> None:
    assert counter_delta(105, 100, 32) == 5
    assert counter_delta(95, 100, 32) == -5
    # int32 wrap: 0x7FFFFFFE -> 7FFFFFFF -> 80000000 -> 80000001 -> 80000002 -> 80000003 is
    # five counts up; read as signed that is 2147483646 -> -2147483645
    assert counter_delta(-2147483645, 2147483646, 32) == 5
    # and the same counter read as unsigned (0x80000003 = 2147483651)
    assert counter_delta(2147483651, 2147483646, 32) == 5
    # 16-bit counter going backwards through zero: 3 -> 65533 is -6
    assert counter_delta(65533, 3, 16) == -6
    with pytest.raises(ValueError, match="at least 2 bits"):
        counter_delta(1, 0, 1)


def test_advance_along_a_straight_line_and_a_quarter_circle() -> None:
    # straight: 2 m at heading 90 degrees ends at (0, 2)
    p = advance(Pose2D(0.0, 0.0, math.pi / 2), 2.0, 0.0)
    assert (p.x, p.y, p.yaw) == pytest.approx((0.0, 2.0, math.pi / 2))
    # a quarter circle of radius 1 turning left from the origin facing +x: arc pi/2 m,
    # ends at (1, 1) facing +y
    p = advance(Pose2D(0.0, 0.0, 0.0), math.pi / 2, math.pi / 2)
    assert (p.x, p.y, p.yaw) == pytest.approx((1.0, 1.0, math.pi / 2))
    # turning in place moves nothing
    p = advance(Pose2D(1.0, 2.0, 0.5), 0.0, 1.0)
    assert (p.x, p.y, p.yaw) == pytest.approx((1.0, 2.0, 1.5))


def test_twist_and_wheel_speeds_are_inverse() -> None:
    # 0.5 m/s and 1 rad/s on a 0.4 m track: the wheels move at 0.5 -+ 0.2 m/s
    assert wheel_speeds(0.5, 1.0, 0.4) == pytest.approx((0.3, 0.7))
    assert body_twist(0.3, 0.7, 0.4) == pytest.approx((0.5, 1.0))


def _mm() -> Counter:
    return Counter(metres_per_count=0.001)


def test_wheels_integrate_a_full_circle_back_to_the_start() -> None:
    # Prepare: a 0.5 m track; the right wheel on a 1.25 m radius, the left on 0.75 m, i.e. the
    # centre on a 1 m circle turning left. One lap: left 2*pi*0.75, right 2*pi*1.25 metres.
    odo = WheelOdometry(_mm(), _mm(), track_width=0.5)
    odo.update(0, 0)
    steps = 40
    for i in range(1, steps + 1):
        left = round(i / steps * 2 * math.pi * 0.75 * 1000)
        right = round(i / steps * 2 * math.pi * 1.25 * 1000)
        pose = odo.update(left, right)
        if i == steps // 4:  # a quarter lap: at (1, 1) facing +y (up to the mm rounding)
            assert (pose.x, pose.y) == pytest.approx((1.0, 1.0), abs=2e-3)
            assert pose.yaw == pytest.approx(math.pi / 2, abs=2e-3)
    # Assert: back at the origin facing +x
    assert (pose.x, pose.y) == pytest.approx((0.0, 0.0), abs=2e-3)
    assert abs(math.remainder(pose.yaw, 2 * math.pi)) < 2e-3
    assert odo.distances == pytest.approx((2 * math.pi * 0.75, 2 * math.pi * 1.25), abs=1e-3)


def test_wheels_go_on_straight_through_a_counter_wrap() -> None:
    # Prepare: encoder counts of a wheel whose motor is mounted mirrored (negative scale),
    # starting just below the int32 limit
    left = Counter(metres_per_count=1e-4)
    right = Counter(metres_per_count=-1e-4)
    odo = WheelOdometry(left, right, track_width=0.4)
    odo.update(2147483000, -2147483000)
    # Execute: +2000 counts on each wheel forwards: left wraps to -2147482296
    pose = odo.update(-2147482296, 2147482296)
    # Assert: 0.2 m straight ahead, no turn
    assert (pose.x, pose.y, pose.yaw) == pytest.approx((0.2, 0.0, 0.0))


def test_without_a_track_width_the_heading_follows_the_yaw_rate() -> None:
    # Prepare: a skid-steer base: the wheels give only the distance
    odo = WheelOdometry(_mm(), _mm())
    odo.update(0, 0)
    # Execute: both odometers +100 mm over 0.1 s while the base reports 1 rad/s
    pose = odo.update(100, 100, yaw_rate=1.0, dt=0.1)
    # Assert: a 0.1 m arc turning 0.1 rad: chord 2 R sin(0.05), R = 1 m, at angle 0.05
    chord = 2 * 1.0 * math.sin(0.05)
    assert (pose.x, pose.y) == pytest.approx((chord * math.cos(0.05), chord * math.sin(0.05)))
    assert pose.yaw == pytest.approx(0.1)
    with pytest.raises(ValueError, match="track_width"):
        WheelOdometry(_mm(), _mm(), track_width=0.0)
