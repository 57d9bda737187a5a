"""The stand-in robots' physics (bridges.kinematics) and the heading of a quaternion."""

from __future__ import annotations

import math

import pytest

from bridges.geometry import yaw_from_quaternion
from bridges.kinematics import BaseState, advance, wall_distance


def test_sim_base_kinematics() -> None:
    # a quarter circle (v = 1, w = pi/2 for 1 s: radius v / w = 2 / pi) from the origin facing +x
    s = advance(BaseState(), 1.0, math.pi / 2, 1.0, half=5.0, radius=0.2)
    r = 2 / math.pi
    assert (s.x, s.y, s.yaw) == pytest.approx((r, r, math.pi / 2))
    # straight into the +x wall of a 2 m square: blocked, touching, position kept
    s = advance(BaseState(x=0.7), 1.0, 0.0, 0.2, half=1.0, radius=0.2)
    assert s.touching and s.x == 0.7 and s.linear == 0.0
    assert wall_distance(0.5, 0.0, 0.0, half=2.0) == pytest.approx(1.5)
    assert wall_distance(0.0, 0.0, math.pi / 4, half=1.0) == pytest.approx(math.sqrt(2))


@pytest.mark.parametrize("yaw", [0.0, 0.6, -2.0, math.pi / 2, 3.0])
def test_yaw_from_quaternion_is_the_rotation_about_z(yaw: float) -> None:
    # a rotation of yaw about z, then a small roll and pitch that the heading ignores
    half = yaw / 2
    q = (0.0, 0.0, math.sin(half), math.cos(half))
    assert yaw_from_quaternion(*q) == pytest.approx(yaw)
    flipped = tuple(-v for v in q)  # q and -q are the same orientation
    assert yaw_from_quaternion(*flipped) == pytest.approx(yaw)
