"""Odometry by integration, for bases that report wheel distances or speeds but no pose.

Pure functions and one small stateful integrator, no I/O: the CAN profiles (``agilex``,
``cia402``) feed them what the base reports and hand the pose to the bridge.

* :func:`counter_delta` is the change of a free-running counter of ``bits`` bits (an encoder
  position, an odometer in millimetres) that may have wrapped around between two readings.
* :func:`advance` moves a pose along an arc: ``distance`` travelled by the base's centre while
  its heading turned by ``turn`` (exact for a constant twist, so the result does not depend on
  how often samples come).
* :class:`WheelOdometry` integrates a differential-drive base from the cumulative distance of
  each wheel (preferred: an odometer does not drift with time as integrated speeds do), with the
  heading either from the wheels (``track_width``) or from a measured yaw rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridges.geometry import Pose2D, wrap_angle


def counter_delta(new: int, old: int, bits: int) -> int:
    """Signed change from ``old`` to ``new`` of a ``bits``-bit counter that wraps around.

    Readings are taken modulo ``2**bits`` (signed or unsigned alike), and the change is the
    one of smallest magnitude: a counter read often enough never moves half its range between
    two readings.
    """
    if bits < 2:
        raise ValueError(f"a counter needs at least 2 bits, got {bits}")
    span = 1 << bits
    half = span >> 1
    return (new - old + half) % span - half


def advance(pose: Pose2D, distance: float, turn: float) -> Pose2D:
    """The pose after the base's centre travelled ``distance`` (m, negative: backwards) along
    an arc over which its heading changed by ``turn`` (rad), starting at ``pose``."""
    if abs(turn) < 1e-9:
        heading = pose.yaw
        return Pose2D(
            pose.x + distance * math.cos(heading),
            pose.y + distance * math.sin(heading),
            wrap_angle(pose.yaw),
        )
    radius = distance / turn
    yaw = pose.yaw + turn
    return Pose2D(
        pose.x + radius * (math.sin(yaw) - math.sin(pose.yaw)),
        pose.y - radius * (math.cos(yaw) - math.cos(pose.yaw)),
        wrap_angle(yaw),
    )


def wheel_motion(left: float, right: float, track_width: float) -> tuple[float, float]:
    """Distance of the centre and turn of a differential-drive base whose left and right wheels
    travelled ``left`` and ``right`` metres, wheels ``track_width`` metres apart."""
    return (left + right) / 2.0, (right - left) / track_width


@dataclass(frozen=True, kw_only=True)
class Counter:
    """How a wheel's raw counter maps to metres travelled."""

    metres_per_count: float
    """Metres the wheel's contact point moves per count (sign: which way is forward)."""
    bits: int = 32
    """Width of the counter: it wraps around modulo ``2**bits``."""


class WheelOdometry:
    """A differential-drive pose integrated from each wheel's counter.

    Call :meth:`update` with each new pair of readings (the first pair only sets the origin).
    With ``track_width`` the heading comes from the difference of the wheels; without it
    (``None``: skid-steer bases, whose effective track width differs from the geometric one)
    pass the base's measured yaw rate and the time since the last pair, and the wheels give
    only the distance travelled.
    """

    def __init__(self, left: Counter, right: Counter, *, track_width: float | None = None) -> None:
        if track_width is not None and not (math.isfinite(track_width) and track_width > 0):
            raise ValueError(f"track_width must be a finite number > 0, got {track_width!r}")
        self._counters = (left, right)
        self._track = track_width
        self._last: tuple[int, int] | None = None
        self.pose = Pose2D(0.0, 0.0, 0.0)
        """The integrated pose (the odometry frame's origin is where the first pair was read)."""
        self.distances = (0.0, 0.0)
        """Metres each wheel travelled since the first pair (left, right)."""

    def update(self, left: int, right: int, *, yaw_rate: float = 0.0, dt: float = 0.0) -> Pose2D:
        """Integrate one pair of raw readings and return the new pose."""
        if self._last is None:
            self._last = (left, right)
            return self.pose
        moved = [
            counter_delta(raw, last, c.bits) * c.metres_per_count
            for raw, last, c in zip((left, right), self._last, self._counters, strict=True)
        ]
        self._last = (left, right)
        self.distances = (self.distances[0] + moved[0], self.distances[1] + moved[1])
        if self._track is not None:
            distance, turn = wheel_motion(moved[0], moved[1], self._track)
        else:
            distance, turn = (moved[0] + moved[1]) / 2.0, yaw_rate * dt
        self.pose = advance(self.pose, distance, turn)
        return self.pose


def body_twist(left: float, right: float, track_width: float) -> tuple[float, float]:
    """Forward speed (m/s) and yaw rate (rad/s) of a differential-drive base whose wheels'
    contact points move at ``left`` and ``right`` m/s."""
    return wheel_motion(left, right, track_width)


def wheel_speeds(linear: float, angular: float, track_width: float) -> tuple[float, float]:
    """Left and right wheel speeds (m/s) that give the base ``linear`` m/s and ``angular``
    rad/s (the inverse of :func:`body_twist`)."""
    half = angular * track_width / 2.0
    return linear - half, linear + half
