"""The worlds behind the ROS 2 stand-in robot (``python -m bridges.ros2.sim_base``), and the
imperfections a real base adds on top of one.

A world advances its base by a tick under a velocity command and reports what the base's
sensors see: the true pose and twist, whether it touches anything, and the scan's beams.

* :class:`KinematicWorld`: the ideal unicycle of :mod:`bridges.kinematics` (no dependencies).
* :class:`PyBulletWorld`: the PyBullet arena of the ``sim`` bridge (same robot models, layouts,
  physics rate and range rays), so a policy trained in simulation meets the same world
  through ROS 2.

:class:`bridges.imperfections.Imperfections` turns the ideal base into a realistic one (the
stand-in applies it): command latency, acceleration limits, and odometry that integrates
noisy, biased measurements (so it drifts away from the true pose while the scan and the bumper
still see the true world).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bridges.geometry import Arena, Pose2D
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

    def carry(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """Put the base at rest at a random place clear of everything (what an operator who
        carries a stuck robot does); its new ``(x, y, yaw)``."""
        ...

    def close(self) -> None: ...


_CARRY_MARGIN = 0.2
"""Metres of clearance around the base where an operator sets it down."""


def _free_pose(arena: Arena, radius: float, rng: np.random.Generator) -> tuple[float, float, float]:
    x, y = arena.sample_free(rng, radius + _CARRY_MARGIN)
    return x, y, float(rng.uniform(-math.pi, math.pi))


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

    def carry(self, rng: np.random.Generator) -> tuple[float, float, float]:
        pose = _free_pose(self.arena, self.radius, rng)
        self.place(*pose)
        return pose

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

    def carry(self, rng: np.random.Generator) -> tuple[float, float, float]:
        pose = _free_pose(self._sim.arena, self.radius, rng)
        self._sim.reset(Pose2D(*pose))
        return pose

    def close(self) -> None:
        self._sim.close()
