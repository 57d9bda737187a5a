"""A real base's departures from an ideal simulated one: command latency, acceleration limits,
odometry noise and drift, wheel friction. Pure Python and numpy.

Two users: the ROS 2 stand-in robot (``bridges.ros2.sim_base``) applies fixed imperfections
to make a realistic base, and the ``sim`` bridge draws new ones at every reset for domain
randomisation (:class:`Randomisation`), so a policy trained in simulation has met what a real
base does before it meets one.

All times are the simulator's seconds.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from bridges.geometry import wrap_angle

Range = tuple[float, float]


@dataclass(kw_only=True)
class Imperfections:
    """One base's imperfections, and the state they need (the command queue, the odometry).

    ``latency``: a command takes effect this long after it arrives. ``accel`` /
    ``angular_accel``: the base's speed changes at most this fast (m/s², rad/s²; 0: at once).
    ``odom_noise``: relative standard deviation of each measured motion increment;
    ``odom_drift``: the systematic relative error of the measured distance, and a heading error
    of as many radians per metre driven (unequal wheels), so the pose drifts. Odometry starts
    at the true pose (:meth:`restart`) and integrates what was measured.
    """

    latency: float = 0.0
    accel: float = 0.0
    angular_accel: float = 0.0
    odom_noise: float = 0.0
    odom_drift: float = 0.0
    seed: int = 0
    _queue: collections.deque[tuple[float, tuple[float, float]]] = field(
        default_factory=collections.deque
    )
    _applied: tuple[float, float] = (0.0, 0.0)
    _output: tuple[float, float] = (0.0, 0.0)
    _true: tuple[float, float, float] | None = None
    _odom: tuple[float, float, float] | None = None
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        for key in ("latency", "accel", "angular_accel", "odom_noise", "odom_drift"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
        self._rng = np.random.default_rng(self.seed)

    @property
    def ideal(self) -> bool:
        """Whether nothing is imperfect (the base is the ideal one)."""
        return not (
            self.latency or self.accel or self.angular_accel or self.odom_noise or self.odom_drift
        )

    def restart(self) -> None:
        """Forget commands in flight, stand still, and take the next true pose as odometry's."""
        self._queue.clear()
        self._applied = self._output = (0.0, 0.0)
        self._true = self._odom = None

    def command(self, now: float, linear: float, angular: float) -> None:
        """A command arrived at ``now``."""
        self._queue.append((now + self.latency, (linear, angular)))

    def drive(self, now: float, dt: float) -> tuple[float, float]:
        """The twist the base's motors produce over the tick starting at ``now``."""
        while self._queue and self._queue[0][0] <= now + 1e-9:
            self._applied = self._queue.popleft()[1]
        self._output = (
            _ramp(self._output[0], self._applied[0], self.accel * dt),
            _ramp(self._output[1], self._applied[1], self.angular_accel * dt),
        )
        return self._output

    def odometry(
        self, x: float, y: float, yaw: float, linear: float, angular: float, dt: float
    ) -> tuple[float, float, float, float, float]:
        """The base's odometry ``(x, y, yaw, linear, angular)`` given its true state after a
        tick of ``dt``: the true motion since the last call, measured with errors, integrated."""
        previous, self._true = self._true, (x, y, yaw)
        if previous is None or self._odom is None or not (self.odom_noise or self.odom_drift):
            self._odom = (x, y, yaw)
            return x, y, yaw, linear, angular
        px, py, pyaw = previous
        forward = (x - px) * math.cos(pyaw) + (y - py) * math.sin(pyaw)
        turn = wrap_angle(yaw - pyaw)
        noise = self._rng.normal(0.0, self.odom_noise, size=2) if self.odom_noise else (0.0, 0.0)
        forward *= 1.0 + self.odom_drift + noise[0]
        turn = turn * (1.0 + noise[1]) + self.odom_drift * abs(forward)
        ox, oy, oyaw = self._odom
        ox += forward * math.cos(oyaw)
        oy += forward * math.sin(oyaw)
        oyaw = wrap_angle(oyaw + turn)
        self._odom = (ox, oy, oyaw)
        return ox, oy, oyaw, forward / dt, turn / dt


def _ramp(current: float, target: float, step: float) -> float:
    if step <= 0:
        return target
    return current + max(-step, min(step, target - current))


@dataclass(frozen=True, kw_only=True)
class Randomisation:
    """Domain randomisation: ranges from which every episode draws its base's imperfections
    (uniformly; a range with equal ends is a fixed value) and a wheel-friction factor."""

    latency: Range = (0.0, 0.0)
    accel: Range = (0.0, 0.0)
    angular_accel: Range = (0.0, 0.0)
    odom_noise: Range = (0.0, 0.0)
    odom_drift: Range = (0.0, 0.0)
    friction: Range = (1.0, 1.0)

    def __post_init__(self) -> None:
        for key in ("latency", "accel", "angular_accel", "odom_noise", "odom_drift", "friction"):
            low, high = getattr(self, key)
            if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
                raise ValueError(f"{key} must be a range 0 <= low <= high, got {[low, high]}")
        if self.friction[0] <= 0:
            raise ValueError(f"friction must be > 0, got {list(self.friction)}")

    @property
    def active(self) -> bool:
        """Whether any episode would differ from the ideal base."""
        return self != Randomisation()

    def draw(self, rng: np.random.Generator) -> tuple[Imperfections, float]:
        """This episode's imperfections and friction factor."""

        def pick(r: Range) -> float:
            return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else r[0]

        imperfections = Imperfections(
            latency=pick(self.latency),
            accel=pick(self.accel),
            angular_accel=pick(self.angular_accel),
            odom_noise=pick(self.odom_noise),
            odom_drift=pick(self.odom_drift),
            seed=int(rng.integers(1 << 31)),
        )
        return imperfections, pick(self.friction)
