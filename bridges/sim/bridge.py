"""The PyBullet bridge: a walled arena with obstacles and a wheeled base, headless by default.

The world is three bodies: the floor, ONE static body holding every wall and obstacle (a
compound shape, so a collision check is a single ``getContactPoints`` call and range rays can
filter on it), and the robot. A goal marker, when shown, is visual only: it never collides.

Speed (see ``bench/bench_sim.py``): the default base is ``diffbot`` (``diffbot.urdf`` beside
this module: two driven wheels and two casters, all sphere contacts), stepped at 30 Hz physics
(6 substeps per 0.2 s control period) with 10 solver iterations: ~25-30 us a substep, about
2,600 task steps/s in the default arena (2,900 empty; 2,000 with 16 range rays) on one core.
At that rate a forward step covers 87-100 % of the commanded distance and a rotation 80-100 %
of the commanded angle within its first period (the conformance suite checks the steady
state); raise ``physics_hz`` for stiffer contact at proportionally lower speed (240 Hz is
~8x slower). ``husky`` (from ``pybullet_data``: skid-steer, 44 kg, 10 links; anisotropic wheel
friction so that it can turn) is available for realism, slower to spin up.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
import numpy.typing as npt

from bridges.base import BridgeUnavailableError, RobotBridge, RobotState
from bridges.geometry import Arena, Pose2D, ray_angles, wrap_angle, yaw_from_quaternion
from bridges.imperfections import Imperfections, Randomisation
from bridges.layouts import LAYOUTS, make_layout
from bridges.options import (
    build_options,
    check_field_types,
    require,
    require_choice,
    require_positive,
)
from bridges.sim.quiet import quiet_fds

with quiet_fds():  # pybullet prints its build banner at import
    import pybullet as pb
    import pybullet_data

_WALL_THICKNESS = 0.1
_WALL_HEIGHT = 0.5
_TOUCH = 1e-3
"""A contact point closer than this (metres) counts as touching."""
_WORLD_GROUP = 2
"""Collision group of the walls-and-obstacles body; range rays hit only this group."""


@dataclass(frozen=True, kw_only=True)
class RobotModel:
    """How to load and drive one wheeled base."""

    urdf: str
    left_joints: tuple[str, ...]
    right_joints: tuple[str, ...]
    wheel_radius: float
    track: float
    """Effective wheel separation used to turn a yaw rate into wheel speeds (for skid-steer
    bases larger than the geometric track, to account for wheel slip)."""
    footprint_radius: float
    spawn_height: float
    """Height of the base frame above the floor when at rest."""
    sensor_height: float
    """Height of the range rays above the base frame."""
    wheel_friction: float
    max_torque: float
    wheel_anisotropy: float = 1.0
    """Friction along the wheel axis relative to rolling friction (skid-steer bases slide)."""


def _model_path(name: str) -> str:
    return str(resources.files("bridges.sim").joinpath(name))


ROBOTS: dict[str, RobotModel] = {
    "diffbot": RobotModel(
        urdf=_model_path("diffbot.urdf"),
        left_joints=("left_wheel_joint",),
        right_joints=("right_wheel_joint",),
        wheel_radius=0.05,
        track=0.26,
        footprint_radius=0.19,
        spawn_height=0.05,
        sensor_height=0.04,
        wheel_friction=3.0,
        max_torque=5.0,
    ),
    "husky": RobotModel(
        urdf=str(pybullet_data.getDataPath()) + "/husky/husky.urdf",
        left_joints=("front_left_wheel", "rear_left_wheel"),
        right_joints=("front_right_wheel", "rear_right_wheel"),
        wheel_radius=0.17775,
        track=0.5708,
        footprint_radius=0.62,
        spawn_height=0.005,
        sensor_height=0.25,
        wheel_friction=1.0,
        max_torque=100.0,
        wheel_anisotropy=0.1,
    ),
}
"""The bases the ``robot`` option can name."""


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Options of the ``"sim"`` bridge (the ``[bridge]`` section with ``type = "sim"``)."""

    gui: bool = False
    """Open the PyBullet GUI window instead of running headless (DIRECT)."""
    realtime: bool = False
    """Sleep so that simulated time keeps pace with the wall clock (useful with ``gui``)."""
    layout: str = "default"
    """Arena layout: ``empty``, ``default`` (paper-like), ``corridor``, ``two_rooms``, ``maze``
    or ``random`` (see ``bridges.layouts``)."""
    layout_seed: int = 0
    """Seed of the ``random`` layout: the same seed always builds the same world."""
    random_obstacles: int = 5
    """How many boxes the ``random`` layout places (fewer if they do not fit)."""
    arena_size: float = 4.0
    """Side of the square arena inside the walls, metres."""
    robot: str = "diffbot"
    """Base model: ``diffbot`` (this package's URDF, fast) or ``husky`` (pybullet_data)."""
    period: float = 0.2
    """Control period: simulated seconds per ``step``."""
    physics_hz: float = 30.0
    """Physics rate; each period is ``round(period * physics_hz)`` equal substeps."""
    solver_iterations: int = 10
    """Bullet constraint-solver iterations per substep (Bullet's default is 50)."""
    max_linear: float = 1.0
    """Speed limit of commands, m/s."""
    max_angular: float = 3.0
    """Yaw-rate limit of commands, rad/s."""
    rays: int = 0
    """Number of horizontal range rays (0: no range sensing)."""
    ray_length: float = 2.0
    """Range of the rays, metres (a ray that hits nothing reports this)."""
    ray_fov: float = 2 * math.pi
    """Angular spread of the rays, radians, centred straight ahead (2 pi: all around)."""
    latency: float | tuple[float, ...] = 0.0
    """Domain randomisation (``bridges.imperfections``), drawn anew at every reset: seconds a
    command takes to act (a number, or ``[low, high]`` to draw each episode's from)."""
    accel: float | tuple[float, ...] = 0.0
    """Linear acceleration limit, m/s² (0: none), or a ``[low, high]`` range."""
    angular_accel: float | tuple[float, ...] = 0.0
    """Yaw acceleration limit, rad/s² (0: none), or a ``[low, high]`` range."""
    odom_noise: float | tuple[float, ...] = 0.0
    """Relative noise of each measured motion increment: the reported pose integrates it."""
    odom_drift: float | tuple[float, ...] = 0.0
    """Systematic odometry error: distance scale, and radians of heading per metre driven."""
    friction: float | tuple[float, ...] = 1.0
    """Factor on the wheels' friction, or a ``[low, high]`` range."""
    randomisation_seed: int = 0
    """Seed of the draws (the same seed draws the same episodes' imperfections)."""

    def randomisation(self) -> Randomisation:
        """The ranges the randomisation options describe."""

        def span(key: str) -> tuple[float, float]:
            value = getattr(self, key)
            values = (value,) if isinstance(value, float) else value
            require(len(values) in (1, 2), key, "must be a number or [low, high]", list(values))
            return (values[0], values[-1])

        keys = ("latency", "accel", "angular_accel", "odom_noise", "odom_drift", "friction")
        return Randomisation(**{key: span(key) for key in keys})

    def __post_init__(self) -> None:
        check_field_types(self)
        self.randomisation()  # a ValueError naming the key if a range is bad
        require_choice("layout", self.layout, LAYOUTS)
        require_choice("robot", self.robot, ROBOTS)
        for key in ("arena_size", "period", "physics_hz", "max_linear", "max_angular"):
            require_positive(key, getattr(self, key))
        require_positive("ray_length", self.ray_length)
        require(0 < self.ray_fov <= 2 * math.pi, "ray_fov", "must be in (0, 2 pi]", self.ray_fov)
        require(self.rays >= 0, "rays", "must be >= 0", self.rays)
        require(
            self.random_obstacles >= 0, "random_obstacles", "must be >= 0", self.random_obstacles
        )
        require(
            self.solver_iterations >= 1, "solver_iterations", "must be >= 1", self.solver_iterations
        )
        require(
            self.period * self.physics_hz >= 0.999,
            "physics_hz",
            "must give at least one physics step per period",
            self.physics_hz,
        )
        radius = ROBOTS[self.robot].footprint_radius
        require(
            self.arena_size > 4 * radius + 0.4,
            "arena_size",
            f"is too small for robot {self.robot!r} (footprint radius {radius} m)",
            self.arena_size,
        )


class PyBulletBridge(RobotBridge):
    """A simulated wheeled base in a PyBullet arena. Options: :class:`SimConfig`."""

    name = "sim"
    can_reset = True

    def __init__(self, **options: Any) -> None:
        config = build_options(SimConfig, options, owner="bridge 'sim'")
        super().__init__(
            period=config.period, max_linear=config.max_linear, max_angular=config.max_angular
        )
        self.config = config
        self._model = ROBOTS[config.robot]
        self._arena = make_layout(
            config.layout,
            size=config.arena_size,
            seed=config.layout_seed,
            obstacles=config.random_obstacles,
            passage=2 * (self._model.footprint_radius + 0.1),
        )
        self._substeps = max(1, round(config.period * config.physics_hz))
        self._time = 0.0
        self._wall_start = time.monotonic()
        self._range_angles = ray_angles(config.rays, config.ray_fov)
        self._randomisation = config.randomisation()
        self._draws = np.random.default_rng(config.randomisation_seed)
        self._imperfect: Imperfections | None = None
        """This episode's imperfections (domain randomisation), ``None``: the ideal base."""
        if config.gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # pybullet would exit the whole process when it cannot open a window.
            raise BridgeUnavailableError(
                "bridge 'sim': gui=True needs a display (DISPLAY is not set); run headless "
                "(gui=false) or under a virtual display such as Xvfb"
            )
        with quiet_fds():
            self._client = pb.connect(pb.GUI if config.gui else pb.DIRECT)
        if self._client < 0:
            raise RuntimeError("could not connect to the PyBullet physics server")
        try:
            self._build()
        except BaseException:
            with quiet_fds():
                pb.disconnect(physicsClientId=self._client)
            raise

    # -- world ----------------------------------------------------------------------------------

    def _build(self) -> None:
        c = self._client
        cfg = self.config
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(cfg.period / self._substeps, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            numSolverIterations=cfg.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        if cfg.gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=c)
            pb.resetDebugVisualizerCamera(
                cfg.arena_size * 1.1, 0, -89.9, [0, 0, 0], physicsClientId=c
            )
        self._floor = self._make_floor()
        self._world = self._make_world(self._arena)
        with quiet_fds():  # the URDF loader prints warnings for links without inertia
            self._robot = pb.loadURDF(
                self._model.urdf,
                [0, 0, self._model.spawn_height],
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=c,
            )
        self._setup_robot()
        self._marker = self._make_marker()
        self._home = self._home_pose()
        self._place(self._home)
        self._initial = pb.saveState(physicsClientId=c)

    def _make_floor(self) -> int:
        c = self._client
        half = self.config.arena_size / 2 + _WALL_THICKNESS
        shape = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        visual = pb.createVisualShape(
            pb.GEOM_BOX,
            halfExtents=[half, half, 0.001],
            rgbaColor=[0.85, 0.85, 0.8, 1],
            physicsClientId=c,
        )
        floor = pb.createMultiBody(0, shape, visual, [0, 0, 0], physicsClientId=c)
        pb.changeDynamics(floor, -1, lateralFriction=1.0, physicsClientId=c)
        pb.setCollisionFilterGroupMask(floor, -1, 1, 0xFF, physicsClientId=c)
        return int(floor)

    def _make_world(self, arena: Arena) -> int:
        """One static body: the four walls and every obstacle as a compound box shape."""
        c = self._client
        h, t = arena.half, _WALL_THICKNESS
        boxes = [
            (0.0, h + t / 2, h + t, t / 2),
            (0.0, -h - t / 2, h + t, t / 2),
            (h + t / 2, 0.0, t / 2, h + t),
            (-h - t / 2, 0.0, t / 2, h + t),
        ] + [(b.x, b.y, b.half_x, b.half_y) for b in arena.obstacles]
        extents = [[hx, hy, _WALL_HEIGHT / 2] for _, _, hx, hy in boxes]
        centres = [[x, y, _WALL_HEIGHT / 2] for x, y, _, _ in boxes]
        n = len(boxes)
        shape = pb.createCollisionShapeArray(
            [pb.GEOM_BOX] * n,
            halfExtents=extents,
            collisionFramePositions=centres,
            physicsClientId=c,
        )
        visual = pb.createVisualShapeArray(
            [pb.GEOM_BOX] * n,
            halfExtents=extents,
            visualFramePositions=centres,
            physicsClientId=c,
        )
        world = pb.createMultiBody(0, shape, visual, [0, 0, 0], physicsClientId=c)
        pb.changeVisualShape(world, -1, rgbaColor=[0.45, 0.42, 0.38, 1], physicsClientId=c)
        pb.setCollisionFilterGroupMask(world, -1, _WORLD_GROUP, 0xFF, physicsClientId=c)
        return int(world)

    def _setup_robot(self) -> None:
        c, r, model = self._client, self._robot, self._model
        names = {
            pb.getJointInfo(r, j, physicsClientId=c)[1].decode(): j
            for j in range(pb.getNumJoints(r, physicsClientId=c))
        }
        self._left = [names[n] for n in model.left_joints]
        self._right = [names[n] for n in model.right_joints]
        self._wheels = self._left + self._right
        self._torques = [model.max_torque] * len(self._wheels)
        for link in range(-1, pb.getNumJoints(r, physicsClientId=c)):
            pb.setCollisionFilterGroupMask(r, link, 1, 0xFF, physicsClientId=c)
            friction = model.wheel_friction if link in self._wheels else 0.0
            pb.changeDynamics(r, link, lateralFriction=friction, physicsClientId=c)
            if link in self._wheels and model.wheel_anisotropy != 1.0:
                # Skid-steer: scale friction along the wheel axis (local y) so the base can turn.
                pb.changeDynamics(
                    r,
                    link,
                    anisotropicFriction=[1.0, model.wheel_anisotropy, 1.0],
                    physicsClientId=c,
                )
        if self._range_angles:
            z = model.sensor_height
            length = self.config.ray_length
            self._ray_from = [[0.0, 0.0, z]] * len(self._range_angles)
            self._ray_to = [
                [length * math.cos(a), length * math.sin(a), z] for a in self._range_angles
            ]

    def _make_marker(self) -> int:
        c = self._client
        visual = pb.createVisualShape(
            pb.GEOM_CYLINDER,
            radius=0.1,
            length=0.02,
            rgbaColor=[0.9, 0.2, 0.2, 1],
            physicsClientId=c,
        )
        return int(pb.createMultiBody(0, -1, visual, [0, 0, -1.0], physicsClientId=c))

    def _home_pose(self) -> Pose2D:
        """The free point nearest the arena centre (on a 5 cm grid), facing +x."""
        clearance = self._model.footprint_radius + 0.05
        step = 0.05
        n = int(self._arena.half / step)
        grid = np.array([(i * step, j * step) for i in range(-n, n + 1) for j in range(-n, n + 1)])
        grid = grid[np.argsort(np.hypot(grid[:, 0], grid[:, 1]), kind="stable")]
        free = np.flatnonzero(self._arena.clearances(grid) > clearance)
        x, y = grid[free[0]]
        return Pose2D(float(x), float(y), 0.0)

    def _place(self, pose: Pose2D) -> None:
        c, r = self._client, self._robot
        orientation = pb.getQuaternionFromEuler([0, 0, pose.yaw])
        pb.resetBasePositionAndOrientation(
            r, [pose.x, pose.y, self._model.spawn_height], orientation, physicsClientId=c
        )
        pb.resetBaseVelocity(r, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for j in self._wheels:
            pb.resetJointState(r, j, 0.0, 0.0, physicsClientId=c)
        self._drive(0.0, 0.0)

    def _drive(self, linear: float, angular: float) -> None:
        model = self._model
        left = (linear - angular * model.track / 2) / model.wheel_radius
        right = (linear + angular * model.track / 2) / model.wheel_radius
        pb.setJointMotorControlArray(
            self._robot,
            self._wheels,
            pb.VELOCITY_CONTROL,
            targetVelocities=[left] * len(self._left) + [right] * len(self._right),
            forces=self._torques,
            physicsClientId=self._client,
        )

    # -- what the platform is ------------------------------------------------------------------

    @property
    def arena(self) -> Arena:
        """The walls and obstacles of the chosen layout."""
        return self._arena

    @property
    def robot_radius(self) -> float:
        return self._model.footprint_radius

    @property
    def range_angles(self) -> tuple[float, ...]:
        return self._range_angles

    @property
    def range_max(self) -> float:
        return self.config.ray_length

    @property
    def home(self) -> Pose2D:
        """Where :meth:`reset` puts the robot when given no pose."""
        return self._home

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return self._substeps

    @property
    def physics_dt(self) -> float:
        """Physics time step, seconds (``period / substeps``)."""
        return self.config.period / self._substeps

    # -- hooks ------------------------------------------------------------------------------------

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState:
        c, robot, world = self._client, self._robot, self._world
        imperfect, dt = self._imperfect, self.physics_dt
        if imperfect is None:
            self._drive(linear, angular)
        else:
            imperfect.command(self._time, linear, angular)
        collided = False
        for k in range(self._substeps):
            if imperfect is not None:
                self._drive(*imperfect.drive(self._time + k * dt, dt))
            pb.stepSimulation(physicsClientId=c)
            if not collided:
                for point in pb.getContactPoints(robot, world, physicsClientId=c):
                    if point[8] < _TOUCH:
                        collided = True
                        break
        self._time += self.config.period
        if self.config.realtime:
            lag = self._time - (time.monotonic() - self._wall_start)
            if lag > 0:
                time.sleep(lag)
        return self._measure(collided)

    def _read_state(self) -> RobotState:
        return self._measure(False)

    def _reset(self, pose: Pose2D | None) -> RobotState:
        # Restoring the saved world first also restores Bullet's contact cache, so an episode
        # started from the same pose evolves identically whatever ran before it.
        pb.restoreState(self._initial, physicsClientId=self._client)
        self._randomise()
        self._place(self._home if pose is None else pose)
        self._wall_start = time.monotonic() - self._time
        return self._measure(False)

    def _randomise(self) -> None:
        """Draw this episode's imperfections and wheel friction (domain randomisation)."""
        if not self._randomisation.active:
            return
        imperfect, friction = self._randomisation.draw(self._draws)
        imperfect.restart()
        self._imperfect = None if imperfect.ideal else imperfect
        for wheel in self._wheels:
            pb.changeDynamics(
                self._robot,
                wheel,
                lateralFriction=self._model.wheel_friction * friction,
                physicsClientId=self._client,
            )

    def _measure(self, collided: bool) -> RobotState:
        c, r = self._client, self._robot
        (x, y, _), (qx, qy, qz, qw) = pb.getBasePositionAndOrientation(r, physicsClientId=c)
        (vx, vy, _), (_, _, wz) = pb.getBaseVelocity(r, physicsClientId=c)
        yaw = yaw_from_quaternion(qx, qy, qz, qw)
        ranges = None
        if self._range_angles:
            length = self.config.ray_length
            hits = pb.rayTestBatch(
                self._ray_from,
                self._ray_to,
                parentObjectUniqueId=r,
                parentLinkIndex=-1,
                collisionFilterMask=_WORLD_GROUP,
                physicsClientId=c,
            )
            ranges = tuple(hit[2] * length for hit in hits)
        linear = vx * math.cos(yaw) + vy * math.sin(yaw)
        if self._imperfect is not None:  # the pose the base's odometry reports
            x, y, yaw, linear, wz = self._imperfect.odometry(
                x, y, yaw, linear, wz, self.config.period
            )
        return RobotState(
            x=x,
            y=y,
            yaw=wrap_angle(yaw),
            linear=linear,
            angular=wz,
            collided=collided,
            ranges=ranges,
            stamp=self._time,
        )

    def _show_marker(self, x: float, y: float) -> None:
        pb.resetBasePositionAndOrientation(
            self._marker, [x, y, 0.011], [0, 0, 0, 1], physicsClientId=self._client
        )

    def _render_rgb(self, width: int, height: int) -> npt.NDArray[np.uint8]:
        c = self._client
        size = self.config.arena_size + 2 * _WALL_THICKNESS
        fov = 60.0
        distance = size / 2 / math.tan(math.radians(fov / 2)) + _WALL_HEIGHT
        view = pb.computeViewMatrix([0, 0, distance], [0, 0, 0], [0, 1, 0], physicsClientId=c)
        projection = pb.computeProjectionMatrixFOV(
            fov, width / height, 0.1, distance + 1.0, physicsClientId=c
        )
        renderer = pb.ER_BULLET_HARDWARE_OPENGL if self.config.gui else pb.ER_TINY_RENDERER
        _, _, rgba, _, _ = pb.getCameraImage(
            width, height, view, projection, renderer=renderer, physicsClientId=c
        )
        image = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        return np.ascontiguousarray(image[:, :, :3])

    def _close(self) -> None:
        # pb.error: already gone (the GUI window was closed).
        with quiet_fds(), contextlib.suppress(pb.error):
            pb.disconnect(physicsClientId=self._client)
