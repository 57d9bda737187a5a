"""Plain planar geometry shared by bridges and tasks: poses, box obstacles, walled arenas.

Coordinates are on the ground plane in metres: ``x`` and ``y`` (the paper's Unity ``x`` and
``z``), ``yaw`` in radians counter-clockwise from the ``+x`` axis. Nothing here imports a
simulator, so a task can reason about free space on any bridge that describes its world.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped into ``[-pi, pi)``."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading of the orientation quaternion ``(x, y, z, w)``: its rotation about ``z`` in
    ``(-pi, pi]`` (roll and pitch ignored), as PyBullet and ROS report orientations."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose: position ``(x, y)`` in metres and heading ``yaw`` in radians."""

    x: float
    y: float
    yaw: float = 0.0

    def __post_init__(self) -> None:
        for key in ("x", "y", "yaw"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"pose {key} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"pose {key} must be finite, got {value!r}")

    def compose(self, other: Pose2D) -> Pose2D:
        """``other`` (given in this pose's frame) in the frame this pose is given in."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.yaw + other.yaw),
        )

    def inverse(self) -> Pose2D:
        """The pose that composes with this one to the identity."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-c * self.x - s * self.y, s * self.x - c * self.y, wrap_angle(-self.yaw))


@dataclass(frozen=True, kw_only=True, slots=True)
class Box:
    """An axis-aligned box obstacle: centre ``(x, y)`` and half extents, metres."""

    x: float
    y: float
    half_x: float
    half_y: float

    def __post_init__(self) -> None:
        if not (self.half_x > 0 and self.half_y > 0):
            raise ValueError(f"box half extents must be > 0, got {self.half_x}, {self.half_y}")

    def distance(self, x: float, y: float) -> float:
        """Distance from ``(x, y)`` to the box (0 inside it)."""
        dx = max(abs(x - self.x) - self.half_x, 0.0)
        dy = max(abs(y - self.y) - self.half_y, 0.0)
        return math.hypot(dx, dy)


@dataclass(frozen=True, kw_only=True)
class Arena:
    """A square walled arena centred on the origin, with box obstacles inside.

    ``size`` is the side of the free square: the walls' inner faces are at ``x, y = +-size/2``.
    """

    name: str
    size: float
    obstacles: tuple[Box, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.size) and self.size > 0):
            raise ValueError(f"arena size must be a finite number > 0, got {self.size!r}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))

    @functools.cached_property
    def _bounds(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Lower and upper corners of the obstacles, ``(N, 2)`` each."""
        lo = [[b.x - b.half_x, b.y - b.half_y] for b in self.obstacles]
        hi = [[b.x + b.half_x, b.y + b.half_y] for b in self.obstacles]
        return np.array(lo, dtype=float).reshape(-1, 2), np.array(hi, dtype=float).reshape(-1, 2)

    @property
    def half(self) -> float:
        """Half the side: the walls' inner faces are at ``+-half``."""
        return self.size / 2.0

    def clearance(self, x: float, y: float) -> float:
        """Distance from ``(x, y)`` to the nearest wall or obstacle (<= 0 outside or inside one)."""
        wall = self.half - max(abs(x), abs(y))
        if not self.obstacles:
            return wall
        return min(wall, min(b.distance(x, y) for b in self.obstacles))

    def clearances(self, points: npt.ArrayLike, *, walls: bool = True) -> npt.NDArray[np.float64]:
        """:meth:`clearance` for an ``(N, 2)`` array of points, vectorised.

        ``walls=False`` measures the distance to the obstacles only (``inf`` with none).
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        wall: npt.NDArray[np.float64] = (
            self.half - np.max(np.abs(pts), axis=1) if walls else np.full(len(pts), np.inf)
        )
        if not self.obstacles:
            return wall
        lo, hi = self._bounds
        outside = np.maximum(lo[None] - pts[:, None], 0.0) + np.maximum(
            pts[:, None] - hi[None], 0.0
        )
        boxes = np.min(np.hypot(outside[..., 0], outside[..., 1]), axis=1)
        result: npt.NDArray[np.float64] = np.minimum(wall, boxes)
        return result

    def is_free(self, x: float, y: float, radius: float) -> bool:
        """Whether a disc of ``radius`` centred at ``(x, y)`` touches no wall and no obstacle."""
        return self.clearance(x, y) > radius

    def sample_free(
        self,
        rng: np.random.Generator,
        radius: float,
        *,
        attempts: int = 10_000,
    ) -> tuple[float, float]:
        """A uniformly random point where a disc of ``radius`` fits.

        Draws in batches from ``rng``, so the result is reproducible from its seed.
        Raises ``ValueError`` when no such point is found in ``attempts`` draws.
        """
        limit = self.half - radius
        if limit <= 0:
            raise ValueError(f"a disc of radius {radius} does not fit in arena {self.name!r}")
        batch = 64
        for _ in range(max(1, attempts // batch)):
            pts = rng.uniform(-limit, limit, size=(batch, 2))
            ok = self.clearances(pts) > radius
            hits = np.flatnonzero(ok)
            if hits.size:
                x, y = pts[hits[0]]
                return float(x), float(y)
        raise ValueError(
            f"no free place for a disc of radius {radius} found in arena {self.name!r} "
            f"after {attempts} draws"
        )


def ray_angles(count: int, fov: float) -> tuple[float, ...]:
    """``count`` range-sensor directions spread over ``fov``, centred straight ahead (a full
    circle when ``fov`` is 2 pi), body frame, radians."""
    if count == 0:
        return ()
    if fov >= 2 * math.pi - 1e-9:
        return tuple(wrap_angle(2 * math.pi * i / count) for i in range(count))
    if count == 1:
        return (0.0,)
    return tuple(-fov / 2 + fov * i / (count - 1) for i in range(count))
