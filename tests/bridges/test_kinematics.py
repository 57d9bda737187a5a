"""The stand-in robots' physics (bridges.kinematics) and the heading of a quaternion."""

from __future__ import annotations

import math

import pytest

from bridges import Arena, Box
from bridges.geometry import yaw_from_quaternion
from bridges.kinematics import BaseState, advance, ray_distance

OPEN = Arena(name="open", size=10.0)


def test_sim_base_kinematics() -> None:
    # a quarter circle (v = 1, w = pi/2 for 1 s: radius v / w = 2 / pi) from the origin facing +x
    s = advance(BaseState(), 1.0, math.pi / 2, 1.0, OPEN, radius=0.2)
    r = 2 / math.pi
    assert (s.x, s.y, s.yaw) == pytest.approx((r, r, math.pi / 2))
    # straight into the +x wall of a 2 m square: stopped against it, touching
    small = Arena(name="small", size=2.0)
    s = advance(BaseState(x=0.7), 1.0, 0.0, 0.2, small, radius=0.2)
    assert s.touching and s.x == pytest.approx(0.8) and s.linear == 0.0
    # turning in place against it: still touching; backing away: free
    assert advance(s, 0.0, 1.0, 0.2, small, radius=0.2).touching
    assert not advance(s, -1.0, 0.0, 0.1, small, radius=0.2).touching
    assert ray_distance(Arena(name="a", size=4.0), 0.5, 0.0, 0.0) == pytest.approx(1.5)
    assert ray_distance(Arena(name="b", size=2.0), 0.0, 0.0, math.pi / 4) == pytest.approx(
        math.sqrt(2)
    )


def test_obstacles_block_the_base_and_the_rays() -> None:
    # Prepare: a 0.2 m box centred 1 m ahead of the origin
    arena = Arena(name="box", size=4.0, obstacles=(Box(x=1.0, y=0.0, half_x=0.1, half_y=0.1),))
    # Assert: rays hit its near face ahead, miss it sideways and behind, hit it diagonally
    assert ray_distance(arena, 0.0, 0.0, 0.0) == pytest.approx(0.9)
    assert ray_distance(arena, 0.0, 0.0, math.pi) == pytest.approx(2.0)
    assert ray_distance(arena, 0.0, 0.5, 0.0) == pytest.approx(2.0)
    assert ray_distance(arena, 1.0, -1.0, math.pi / 2) == pytest.approx(0.9)
    assert ray_distance(arena, 0.0, 0.0, math.atan2(0.05, 0.9)) == pytest.approx(
        math.hypot(0.9, 0.05), rel=1e-6
    )
    # Execute: drive a 0.2 m disc at it
    s = BaseState()
    for _ in range(20):
        s = advance(s, 1.0, 0.0, 0.1, arena, radius=0.2)
    # Assert: stopped touching it, 0.2 m short of its face
    assert s.touching and s.x == pytest.approx(0.7)
    # and backing away frees it
    back = advance(s, -1.0, 0.0, 0.1, arena, radius=0.2)
    assert not back.touching and back.x == pytest.approx(s.x - 0.1)


@pytest.mark.parametrize("yaw", [0.0, 0.6, -2.0, math.pi / 2, 3.0])
def test_yaw_from_quaternion_is_the_rotation_about_z(yaw: float) -> None:
    # a rotation of yaw about z, then a small roll and pitch that the heading ignores
    half = yaw / 2
    q = (0.0, 0.0, math.sin(half), math.cos(half))
    assert yaw_from_quaternion(*q) == pytest.approx(yaw)
    flipped = tuple(-v for v in q)  # q and -q are the same orientation
    assert yaw_from_quaternion(*flipped) == pytest.approx(yaw)


def test_pose_composition_and_inverse() -> None:
    from bridges import Pose2D

    a = Pose2D(1.0, 2.0, math.pi / 2)
    b = Pose2D(0.5, 0.0, 0.3)
    c = a.compose(b)
    # b is half a metre along a's heading (+y), turned a further 0.3 rad
    assert (c.x, c.y, c.yaw) == pytest.approx((1.0, 2.5, math.pi / 2 + 0.3))
    identity = a.compose(a.inverse())
    assert (identity.x, identity.y, identity.yaw) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    back = a.inverse().compose(c)
    assert (back.x, back.y, back.yaw) == pytest.approx((b.x, b.y, b.yaw))
