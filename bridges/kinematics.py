"""An ideal differential-drive base in a walled arena with box obstacles: the physics of the
stand-in robots (``bridges.ros2.sim_base``, ``bridges.real_robot.sim_base``). Pure Python.

The base is a disc; a motion into a wall or an obstacle stops where the disc meets it, and the
base reports ``touching`` for as long as it stays there (turning in place included), as a
real base against a wall does with its bumper pressed, until it backs away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridges.geometry import Arena, wrap_angle


@dataclass
class BaseState:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    linear: float = 0.0
    angular: float = 0.0
    touching: bool = False


CONTACT = 1e-3
"""A base whose disc is within this of a wall or obstacle touches it (its bumper is pressed)."""


def _pose_at(
    state: BaseState, linear: float, angular: float, t: float
) -> tuple[float, float, float]:
    """Where a constant twist takes the base from ``state`` after ``t`` seconds."""
    if abs(angular) > 1e-9:
        yaw = state.yaw + angular * t
        x = state.x + linear / angular * (math.sin(yaw) - math.sin(state.yaw))
        y = state.y - linear / angular * (math.cos(yaw) - math.cos(state.yaw))
        return x, y, yaw
    return (
        state.x + linear * t * math.cos(state.yaw),
        state.y + linear * t * math.sin(state.yaw),
        state.yaw,
    )


def advance(
    state: BaseState, linear: float, angular: float, dt: float, arena: Arena, radius: float
) -> BaseState:
    """The state ``dt`` seconds later under a constant twist. A base that would hit a wall or an
    obstacle of ``arena`` stops against it (and keeps turning in place); it touches whatever
    its disc is within :data:`CONTACT` of, for as long as it stays there."""
    x, y, yaw = _pose_at(state, linear, angular, dt)
    if arena.clearance(x, y) < radius:  # blocked: stop where the disc meets the obstacle
        lo, hi = 0.0, dt
        for _ in range(30):
            mid = (lo + hi) / 2
            mx, my, _ = _pose_at(state, linear, angular, mid)
            lo, hi = (mid, hi) if arena.clearance(mx, my) >= radius else (lo, mid)
        x, y, _ = _pose_at(state, linear, angular, lo)
        linear = 0.0
    touching = arena.clearance(x, y) <= radius + CONTACT
    return BaseState(x, y, wrap_angle(yaw), linear, angular, touching)


def ray_distance(arena: Arena, x: float, y: float, angle: float) -> float:
    """Distance from ``(x, y)`` along ``angle`` to the first wall or obstacle of ``arena``."""
    c, s = math.cos(angle), math.sin(angle)
    half = arena.half
    best = math.inf
    if abs(c) > 1e-12:
        best = min(best, ((half if c > 0 else -half) - x) / c)
    if abs(s) > 1e-12:
        best = min(best, ((half if s > 0 else -half) - y) / s)
    for box in arena.obstacles:  # slab test against each box
        near, far = -math.inf, math.inf
        for origin, direction, centre, extent in (
            (x, c, box.x, box.half_x),
            (y, s, box.y, box.half_y),
        ):
            if abs(direction) < 1e-12:
                if abs(origin - centre) > extent:
                    near, far = math.inf, -math.inf
                continue
            t1 = (centre - extent - origin) / direction
            t2 = (centre + extent - origin) / direction
            near, far = max(near, min(t1, t2)), min(far, max(t1, t2))
        if near <= far and far >= 0:
            best = min(best, max(near, 0.0))
    return max(0.0, best)
