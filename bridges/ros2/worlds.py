"""The worlds behind the ROS 2 stand-in robot (``python -m bridges.ros2.sim_base``), and the
imperfections a real base adds on top of one.

A world advances its base by a tick under a velocity command and reports what the base's
sensors see: the true pose and twist, whether it touches anything, and the scan's beams.

* :class:`KinematicWorld`: the ideal unicycle of :mod:`bridges.kinematics` (no dependencies).
* :class:`PyBulletWorld`: the PyBullet arena of the ``sim`` bridge (same robot models, layouts,
  physics rate and range rays), so a policy trained in simulation meets the same world
  through ROS 2.

:class:`Imperfections` turns the ideal base into a realistic one: command latency,
acceleration limits, and odometry that integrates noisy, biased wheel measurements (so it
drifts away from the true pose while the scan and the bumper still see the true world).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from bridges.geometry import Pose2D, wrap_angle
from bridges.kinematics import BaseState, advance, ray_distance
from bridges.layouts import make_layout


@dataclass(frozen=True, kw_only=True)
class Sensed:
    """What the base's sensors report after a tick (ground truth; odometry comes later)."""

    x: float
    y: float
    yaw: float
    linear: float
    angular: float
    touching: bool
    beams: tuple[float, ...]
    """Scan distances, beam ``i`` at ``beam_angles[i]`` of the world (body frame)."""


class World(Protocol):
    beam_angles: tuple[float, ...]
    scan_range: float

    def advance(self, linear: float, angular: float, dt: float) -> Sensed: ...

    def close(self) -> None: ...


class KinematicWorld:
    """An ideal unicycle in a layout of box obstacles; ``beams`` evenly spaced scan beams."""

    def __init__(
        self,
        *,
        layout: str,
        arena_size: float,
        radius: float,
        layout_seed: int = 0,
        start: tuple[float, float, float],
        beams: int,
        scan_range: float,
        mount: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.arena = make_layout(layout, size=arena_size, seed=layout_seed)
        self.radius = radius
        self.state = BaseState(*start)
        self.scan_range = scan_range
        self.mount = mount
        """The laser's ``(x, y, yaw)`` in the base frame; its beams start there."""
        self.beam_angles = tuple(-math.pi + 2 * math.pi * i / beams for i in range(beams))

    def advance(self, linear: float, angular: float, dt: float) -> Sensed:
        st = self.state = advance(self.state, linear, angular, dt, self.arena, self.radius)
        mx, my, myaw = self.mount
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        lx, ly = st.x + c * mx - s * my, st.y + s * mx + c * my
        beams = tuple(
            min(self.scan_range, ray_distance(self.arena, lx, ly, st.yaw + myaw + a))
            for a in self.beam_angles
        )
        return Sensed(
            x=st.x,
            y=st.y,
            yaw=st.yaw,
            linear=st.linear,
            angular=st.angular,
            touching=st.touching,
            beams=beams,
        )

    def place(self, x: float, y: float, yaw: float) -> None:
        self.state = BaseState(x, y, yaw)

    def close(self) -> None:
        pass


class PyBulletWorld:
    """The ``sim`` bridge's arena, one physics step per tick (``1 / rate`` seconds)."""

    def __init__(
        self,
        *,
        layout: str,
        arena_size: float,
        robot: str,
        layout_seed: int = 0,
        rate: float,
        start: tuple[float, float, float] | None,
        beams: int,
        scan_range: float,
    ) -> None:
        from bridges.sim import PyBulletBridge  # pybullet only when this world is chosen

        self._sim = PyBulletBridge(
            layout=layout,
            layout_seed=layout_seed,
            arena_size=arena_size,
            robot=robot,
            period=1.0 / rate,
            physics_hz=rate,
            rays=beams,
            ray_length=scan_range,
            max_linear=10.0,
            max_angular=10.0,
        )
        self._sim.reset(Pose2D(*start) if start is not None else None)
        self.scan_range = scan_range
        self.beam_angles = self._sim.range_angles
        self.radius = self._sim.robot_radius

    def advance(self, linear: float, angular: float, dt: float) -> Sensed:
        state = self._sim.step(linear, angular)  # dt is one tick: the bridge's own period
        return Sensed(
            x=state.x,
            y=state.y,
            yaw=state.yaw,
            linear=state.linear,
            angular=state.angular,
            touching=state.collided,
            beams=state.ranges or (),
        )

    def close(self) -> None:
        self._sim.close()


@dataclass(kw_only=True)
class Imperfections:
    """A real base's departures from the ideal one, all in simulated seconds.

    ``latency``: a command takes effect this long after it arrives. ``accel`` /
    ``angular_accel``: the base's speed changes at most this fast (m/s², rad/s²; 0: at once).
    ``odom_noise``: relative standard deviation of each tick's measured speeds; ``odom_drift``:
    the systematic relative error of the measured forward speed, and a heading error of as many
    radians per metre driven (unequal wheels), so the pose drifts. Odometry starts at the true
    pose and integrates what was measured.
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
    _odom: tuple[float, float, float] | None = None
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        for key in ("latency", "accel", "angular_accel", "odom_noise", "odom_drift"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
        self._rng = np.random.default_rng(self.seed)

    def command(self, now: float, linear: float, angular: float) -> None:
        """A command arrived at simulated time ``now``."""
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

    def odometry(self, sensed: Sensed, dt: float) -> tuple[float, float, float, float, float]:
        """The base's odometry after a tick: ``(x, y, yaw, linear, angular)``."""
        if self._odom is None or not (self.odom_noise or self.odom_drift):
            self._odom = (sensed.x, sensed.y, sensed.yaw)
            return sensed.x, sensed.y, sensed.yaw, sensed.linear, sensed.angular
        noise = self._rng.normal(0.0, self.odom_noise, size=2) if self.odom_noise else (0.0, 0.0)
        linear = sensed.linear * (1.0 + self.odom_drift + noise[0])
        angular = sensed.angular * (1.0 + noise[1]) + self.odom_drift * abs(sensed.linear)
        x, y, yaw = self._odom
        x += linear * dt * math.cos(yaw)
        y += linear * dt * math.sin(yaw)
        yaw = wrap_angle(yaw + angular * dt)
        self._odom = (x, y, yaw)
        return x, y, yaw, linear, angular


def _ramp(current: float, target: float, step: float) -> float:
    if step <= 0:
        return target
    return current + max(-step, min(step, target - current))
