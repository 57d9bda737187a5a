"""The stand-in robots' physics (bridges.kinematics)."""

from __future__ import annotations

import math

import pytest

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
