"""An ideal differential-drive base in a walled square: the physics of the stand-in robots
(``bridges.ros2.sim_base``, ``bridges.real_robot.sim_base``). Pure Python, no dependencies."""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridges.geometry import wrap_angle


@dataclass
class BaseState:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    linear: float = 0.0
    angular: float = 0.0
    touching: bool = False


def advance(
    state: BaseState, linear: float, angular: float, dt: float, half: float, radius: float
) -> BaseState:
    """The state ``dt`` seconds later under a constant twist; the base stops at a wall."""
    if abs(angular) > 1e-9:
        yaw = state.yaw + angular * dt
        x = state.x + linear / angular * (math.sin(yaw) - math.sin(state.yaw))
        y = state.y - linear / angular * (math.cos(yaw) - math.cos(state.yaw))
    else:
        yaw = state.yaw
        x = state.x + linear * dt * math.cos(yaw)
        y = state.y + linear * dt * math.sin(yaw)
    limit = half - radius
    touching = abs(x) > limit or abs(y) > limit
    if touching:  # blocked: keep the old position, keep turning in place
        x, y, linear = state.x, state.y, 0.0
    return BaseState(x, y, wrap_angle(yaw), linear, angular, touching)


def wall_distance(x: float, y: float, angle: float, half: float) -> float:
    """Distance from ``(x, y)`` along ``angle`` to the walls of the square ``[-half, half]^2``."""
    c, s = math.cos(angle), math.sin(angle)
    best = math.inf
    if abs(c) > 1e-12:
        best = min(best, ((half if c > 0 else -half) - x) / c)
    if abs(s) > 1e-12:
        best = min(best, ((half if s > 0 else -half) - y) / s)
    return max(0.0, best)
