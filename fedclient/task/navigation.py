"""The paper's navigation task as a Gymnasium environment, on top of any robot bridge.

Gutierrez, Rincon and Julian (Electronics 2025, 14, 1323), sections 4.1 and 4.2: a mobile robot
must reach a target without colliding. By default this module implements that, with the two
deviations listed under **Reward**:

* **Observation** (7 values, float32): agent x, agent z (the bridge's ``y``: the ground plane),
  target x, target z, angle to target, distance to target, goal-reached flag. The angle is the
  signed heading error ``wrap(bearing_to_target - yaw)`` in radians, positive when the target is
  to the robot's left, so a policy knows which way to turn (the paper's observation carries no
  heading otherwise).
* **Actions** (``Discrete(3)``): 0 forward at ``forward_speed``, 1 rotate left and 2 rotate right
  at ``turn_speed``, each held for one control period. With ``actions = "continuous"`` the
  action is instead a ``Box`` of two values, ``(linear, angular)`` in m/s and rad/s, within
  ``[-reverse_speed, forward_speed]`` and ``[-turn_speed, turn_speed]`` (both within the
  bridge's velocity limits, checked at construction); a value outside is clipped to the box.
* **Reward**: the goal reward when the goal is reached (distance <= ``goal_radius``), ``-1``
  on a collision (contact with anything but the floor and the target), ``+0.1`` when the
  distance AND the absolute angle are both below their values at the episode's first step,
  ``-0.01`` otherwise. Goal takes precedence if both happen in one step (the order of the
  paper's piecewise definition). Two deviations from the paper, both configurable:

  - The goal is worth ``+10``, not ``+1`` (:meth:`NavigationConfig.paper` restores it).
    Hovering near the target (turning back and forth once closer and better aligned than at
    the start) earns ``+0.1`` a step, worth ``0.1 / (1 - gamma)`` to a learner: 1 or more for
    any discount of 0.9 or more, so with ``+1`` greedy policies learn to hover
    (docs/RESULTS.md: 0% greedy success with gamma 0.99, 60-67% with 0.8-0.9, 93% with
    ``+10`` and 0.95).
  - The distance must be below its reference by more than ``progress_tolerance`` (1 cm), so a
    turn in place, which leaves it equal but for wheel slip, earns ``-0.01`` whichever way it
    turns.
* **Termination** on goal or collision. The task sets no episode limit of its own: a
  ``TimeLimit`` wrapper truncates it (``fedclient.task.TimeLimit``, which calls
  :meth:`NavigationEnv.truncate`; 200 steps unless configured, the paper's evaluation limit).
  **Truncation** also when the bridge stopped the base (an emergency stop, lost odometry, the
  geofence): then the step's reward is 0, ``info["outcome"]`` is ``"interrupted"`` and
  ``info["interruption"]`` the reason.

Whenever an episode ends (a time limit included) the bridge is told to halt the base, so a real
robot stands still while its robot trains or waits for the server; on a bridge that cannot
teleport, ``reset`` first has the bridge recover (back away from what the last episode ran
into, see :meth:`bridges.RobotBridge.recover`).

Optional extensions, all off by default: ``normalize_observations``, range-sensor rays
(``range_rays``) and the measured twist (``observe_velocity``) appended to the observation,
and the ``progress_reference = "previous"`` shaping the paper compared against (distance
compared with the previous step's, not the first).

Robot and target spawn at random collision-free places drawn from the environment's seeded
``np_random``, so an episode is reproducible from ``reset(seed=...)``. By default the target is
placed where the straight way from the robot is free (``spawn_clear_path``): the paper's
observation cannot perceive obstacles, and in an arena with obstacles about half of all random
pairs would otherwise need a memorised detour. On a bridge that cannot reset (a real robot) only
the target is re-sampled around wherever the robot is.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from bridges import (
    Arena,
    EpisodeInterrupted,
    Pose2D,
    RobotBridge,
    RobotState,
    make_bridge,
    wrap_angle,
)
from fedrl.options import (
    build_options,
    check_field_types,
    require,
    require_choice,
    require_positive,
)

FORWARD, LEFT, RIGHT = 0, 1, 2
"""The three discrete actions."""

Observation = npt.NDArray[np.float32]
Action = Any
"""A discrete action index, or a continuous ``(linear, angular)`` pair (an array)."""

_SPAWN_ATTEMPTS = 200
"""Robot poses tried before a spawn that meets every rule is given up (``ValueError``)."""
_TARGET_BATCHES = 8
"""Batches of 64 target candidates tried for one robot pose."""
_RECENT = 20
"""Episodes the recent success rate in the bridge's status is taken over."""
_PATH_SAMPLES = 81
"""Points checked along a straight way (5 cm apart on the arena diagonal of 4 m arena)."""


@dataclass(frozen=True, kw_only=True)
class NavigationConfig:
    """Every constant of the task (the ``[task]`` TOML section). Defaults are the paper's but
    for the goal reward (+10, see the module docstring); :meth:`paper` gives the paper's +1.

    The paper leaves its Unity constants unstated; the defaults make a 4 m arena in which a
    straight run between random spawn points takes ~20 forward steps and a half turn ~10
    rotations, so a 200-step episode is never hopeless and a DDQN learns it within a few
    hundred episodes.
    """

    control_period: float = 0.2
    """Seconds each action is held (the bridge's period must match)."""
    forward_speed: float = 0.5
    """Speed of the forward action, m/s (0.1 m per default period); with continuous actions,
    the fastest forward command."""
    turn_speed: float = 1.5
    """Yaw rate of the rotate actions, rad/s (~17 degrees per default period); with continuous
    actions, the fastest turn either way."""
    goal_radius: float = 0.3
    """The goal is reached when the robot's centre is this close to the target, metres."""
    arena_size: float = 4.0
    """Side of the square arena, metres (passed to the sim bridge; on a bridge without a world
    model, the square around the origin where targets are placed)."""
    min_target_distance: float = 0.8
    """Smallest spawn distance between robot and target, metres."""
    spawn_margin: float = 0.05
    """Clearance kept between spawn places and obstacles beyond the robot's radius, metres."""
    spawn_clear_path: bool = True
    """Place the target where the straight way from the robot is free of obstacles. The
    paper's observation cannot perceive obstacles, so a target hidden behind one can only be
    reached by memorising the map (about half of all random pairs in the default arena);
    ``false`` places robot and target independently (then consider ``range_rays``)."""
    path_margin: float = 0.15
    """With ``spawn_clear_path``: free width kept on each side of the robot's footprint along
    the straight way, metres (room for the heading error of a discrete rotation step)."""
    goal_reward: float = 10.0
    """Reward for reaching the goal. The paper's +1 is worth less than hovering near the target
    for ``progress_reward`` a step at the discounts that learn (see the module docstring);
    +10 with the learner's gamma 0.95 is the pair measured to learn (docs/RESULTS.md)."""
    collision_reward: float = -1.0
    """Reward for a collision (the paper: -1)."""
    progress_reward: float = 0.1
    """Reward when distance and angle are both below their reference values (the paper: +0.1)."""
    step_reward: float = -0.01
    """Reward otherwise (the paper: -0.01)."""
    progress_reference: str = "initial"
    """``initial``: compare the distance with its value at the first step (the paper's choice);
    ``previous``: with the previous step's (the variant the paper compared against)."""
    progress_tolerance: float = 0.01
    """Metres the distance must fall below its reference to count as progress (a deviation
    from the paper, which compares strictly). A rotation in place leaves the distance equal in
    the paper's kinematics, but a wheeled base slips: in the PyBullet arena one in-place turn
    moves the base 0.1-2 mm (7 mm over 40 turns), and the sign of that slip depends on the
    turn's direction, so a strict comparison paid +0.1 for turning left and -0.01 for the
    mirror-image right turn. 0.01 m lies above that slip and is a tenth of the default forward
    step (``forward_speed * control_period`` = 0.1 m), which it must stay below."""
    normalize_observations: bool = False
    """Scale positions by the arena half side, the angle by pi, the distance by the arena
    diagonal and ranges by ``range_max``, so every value lies in about [-1, 1]."""
    observe_velocity: bool = False
    """Append the base's measured forward speed and yaw rate (from the bridge's state) to the
    observation. A memoryless policy cannot otherwise tell how its base is still moving: with
    command latency or acceleration limits (a real base, or domain randomisation) that
    matters."""
    range_rays: int = 0
    """Append this many range readings to the observation (0: the paper's 7 values only)."""
    range_max: float = 2.0
    """Range of the rays, metres."""
    actions: str = "discrete"
    """``discrete``: the paper's three actions (forward, rotate left, rotate right);
    ``continuous``: any ``(linear, angular)`` velocity pair in
    ``[-reverse_speed, forward_speed] x [-turn_speed, turn_speed]`` (for Gaussian policies)."""
    reverse_speed: float = 0.0
    """With ``actions = "continuous"``: the fastest backward speed a policy may command, m/s
    (0: forward only, as the discrete robot; the paper's observation sees nothing behind)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for key in ("control_period", "forward_speed", "turn_speed", "goal_radius", "arena_size"):
            require_positive(key, getattr(self, key))
        require_positive("range_max", self.range_max)
        require_choice("actions", self.actions, ("discrete", "continuous"))
        speed = self.reverse_speed
        require(math.isfinite(speed) and speed >= 0, "reverse_speed", "must be >= 0", speed)
        require(self.range_rays >= 0, "range_rays", "must be >= 0", self.range_rays)
        for key in ("min_target_distance", "spawn_margin", "path_margin"):
            value = getattr(self, key)
            require(math.isfinite(value) and value >= 0, key, "must be a finite number >= 0", value)
        for key in ("goal_reward", "collision_reward", "progress_reward", "step_reward"):
            require(math.isfinite(getattr(self, key)), key, "must be finite", getattr(self, key))
        require_choice("progress_reference", self.progress_reference, ("initial", "previous"))
        step = self.forward_speed * self.control_period
        tolerance = self.progress_tolerance
        require(
            math.isfinite(tolerance) and 0.0 <= tolerance < step,
            "progress_tolerance",
            f"must be >= 0 and below the forward step ({step:g} m)",
            tolerance,
        )
        require(
            self.min_target_distance > self.goal_radius,
            "min_target_distance",
            f"must exceed goal_radius ({self.goal_radius})",
            self.min_target_distance,
        )

    @classmethod
    def paper(cls, **overrides: Any) -> NavigationConfig:
        """The paper's reward (+1 goal), optionally with other fields changed. It keeps
        ``progress_tolerance``: a strict comparison would not be the paper's rule on a base
        that slips, but a bias between left and right turns."""
        values: dict[str, Any] = {"goal_reward": 1.0, **overrides}
        return cls(**values)

    @classmethod
    def from_mapping(cls, section: Mapping[str, object]) -> NavigationConfig:
        """Build from a ``[task]`` section; an unknown key is a ``ValueError`` naming it."""
        return build_options(cls, section, owner="task config")


# Bridge options the task sets itself when it builds its own sim bridge.
_TASK_OWNED = {
    "period": "control_period",
    "rays": "range_rays",
    "ray_length": "range_max",
    "arena_size": "arena_size",
}


class NavigationEnv(gym.Env[Observation, Any]):
    """The navigation task (see the module docstring) on ``bridge``.

    ``bridge=None`` builds a PyBullet bridge (``make_bridge("sim", **bridge_options)``) that the
    environment owns and closes; a bridge passed in is left open for its owner unless
    ``owns_bridge`` is true (then :meth:`close`, or a config mismatch, closes it and so stops a
    real base). ``config`` is a :class:`NavigationConfig` or a mapping of its fields.
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 5}  # noqa: RUF012

    def __init__(
        self,
        bridge: RobotBridge | None = None,
        config: NavigationConfig | Mapping[str, object] | None = None,
        *,
        bridge_options: Mapping[str, object] | None = None,
        render_mode: str | None = None,
        owns_bridge: bool | None = None,
    ) -> None:
        if config is None:
            config = NavigationConfig()
        elif not isinstance(config, NavigationConfig):
            config = NavigationConfig.from_mapping(config)
        self.config = config
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self._owns_bridge = bridge is None if owns_bridge is None else owns_bridge
        if bridge is None:
            bridge = self._make_sim_bridge(dict(bridge_options or {}))
        elif bridge_options:
            raise ValueError("pass either a bridge or bridge_options, not both")
        try:
            _check_bridge(bridge, config)
        except ValueError:
            if self._owns_bridge:
                bridge.close()
            raise
        self.bridge = bridge
        self.metadata = {**self.metadata, "render_fps": 1.0 / config.control_period}
        arena = bridge.arena
        self.arena = arena if arena is not None else Arena(name="open", size=config.arena_size)
        self._twists = {
            FORWARD: (config.forward_speed, 0.0),
            LEFT: (0.0, config.turn_speed),
            RIGHT: (0.0, -config.turn_speed),
        }
        self.action_space: gym.spaces.Discrete | gym.spaces.Box = _action_space(config)
        self._low, self._high, self._scale = self._bounds()
        self.observation_space = gym.spaces.Box(self._low, self._high, dtype=np.float32)
        self._state: RobotState | None = None
        self._target = (0.0, 0.0)
        self._done = True
        self._steps = 0
        self._d0 = self._a0 = self._d_prev = 0.0
        self._episodes = 0
        self._outcomes: collections.deque[str] = collections.deque(maxlen=_RECENT)

    def _make_sim_bridge(self, options: dict[str, object]) -> RobotBridge:
        cfg = self.config
        clash = sorted(set(options) & set(_TASK_OWNED))
        if clash:
            raise ValueError(
                f"bridge option(s) {', '.join(clash)} are set by the task config "
                f"({', '.join(_TASK_OWNED[k] for k in clash)}); set them there"
            )
        options.update(
            period=cfg.control_period,
            rays=cfg.range_rays,
            ray_length=cfg.range_max,
            arena_size=cfg.arena_size,
        )
        if self.render_mode == "human":
            options.setdefault("gui", True)
            options.setdefault("realtime", True)
        return make_bridge("sim", **options)

    def _bounds(self) -> tuple[Observation, Observation, Observation]:
        cfg = self.config
        half = self.arena.half
        diagonal = self.arena.size * math.sqrt(2.0)
        pos = half + 0.5
        low = [-pos, -pos, -half, -half, -math.pi, 0.0, 0.0] + [0.0] * cfg.range_rays
        high = [pos, pos, half, half, math.pi, diagonal + 1.0, 1.0]
        high += [cfg.range_max] * cfg.range_rays
        scale = [half] * 4 + [math.pi, diagonal, 1.0] + [cfg.range_max] * cfg.range_rays
        if cfg.observe_velocity:
            speeds = [self.bridge.max_linear, self.bridge.max_angular]
            low += [-v for v in speeds]
            high += speeds
            scale += speeds
        lo, hi, sc = (np.asarray(v, dtype=np.float32) for v in (low, high, scale))
        if cfg.normalize_observations:
            lo, hi = lo / sc, hi / sc
        else:
            sc = np.ones_like(sc)
        return lo, hi, sc

    # -- gymnasium API ---------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Start an episode: respawn the robot (where the bridge can) and place a new target.

        ``options`` may fix ``"robot_pose"`` ``(x, y, yaw)`` and/or ``"target"`` ``(x, y)``
        instead of sampling them (scripted tests, fixed evaluation sets).
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"robot_pose", "target"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; known: robot_pose, target")
        if "robot_pose" in options and not self.bridge.can_reset:
            raise ValueError(f"bridge {self.bridge.name!r} cannot reset the robot's pose")
        pose, target = self._spawn(options)
        # a base that cannot teleport first gets clear of what the last episode ran into
        state = self.bridge.reset(pose) if pose is not None else self.bridge.recover()
        if target is None:  # a robot that stays where it is: place the target around it
            target = self._sample_target(state.x, state.y)
        tx, ty = target
        self._target = (tx, ty)
        self.bridge.show_marker(tx, ty)
        self._state = state
        self._steps = 0
        self._done = False
        distance, angle = self._relative(state)
        self._d0 = self._d_prev = distance
        self._a0 = abs(angle)
        return self._observe(state, distance, angle, False), self._info(
            distance, angle, False, False
        )

    def _spawn(self, options: dict[str, Any]) -> tuple[Pose2D | None, tuple[float, float] | None]:
        """Robot pose (``None``: the robot stays) and target (``None``: sample around it)."""
        given_pose = options.get("robot_pose")
        given_target = options.get("target")
        pose = Pose2D(*(float(v) for v in given_pose)) if given_pose is not None else None
        target = (float(given_target[0]), float(given_target[1])) if given_target else None
        if not self.bridge.can_reset or (target is not None and pose is not None):
            return pose, target
        rng = self.np_random
        clearance = self.bridge.robot_radius + self.config.spawn_margin
        for _ in range(_SPAWN_ATTEMPTS):
            robot = pose
            if robot is None:
                x, y = self.arena.sample_free(rng, clearance)
                robot = Pose2D(x, y, float(rng.uniform(-math.pi, math.pi)))
            if target is not None:
                if self._paths_clear(robot.x, robot.y, np.array([target]))[0]:
                    return robot, target
                continue
            goal = self._find_target(robot.x, robot.y)
            if goal is not None:
                return robot, goal
            if pose is not None:
                break
        raise ValueError(
            f"no spawn meeting the rules found in arena {self.arena.name!r} "
            f"(min_target_distance={self.config.min_target_distance}, "
            f"spawn_clear_path={self.config.spawn_clear_path})"
        )

    def _sample_target(self, x: float, y: float) -> tuple[float, float]:
        """A target for a robot that stays where it is (a real base). One that ended its last
        episode close to an obstacle cannot have a straight way whose start clears it, so the
        rules relax rather than fail: first the way's start (within the footprint) is not
        checked, then the way is not checked at all."""
        for relax in (0, 1, 2):
            target = self._find_target(x, y, relax=relax)
            if target is not None:
                return target
        raise ValueError(f"no target place found around ({x:.2f}, {y:.2f})")

    def _find_target(self, x: float, y: float, relax: int = 0) -> tuple[float, float] | None:
        """A target place for a robot at ``(x, y)``, drawn in batches; ``None`` if none found.

        ``relax``: 0 the full rules; 1 the straight way's first footprint radius unchecked; 2
        the straight way unchecked."""
        cfg, arena = self.config, self.arena
        clearance = self.bridge.robot_radius + cfg.spawn_margin
        limit = arena.half - clearance
        for _ in range(_TARGET_BATCHES):
            candidates = self.np_random.uniform(-limit, limit, size=(64, 2))
            ok = arena.clearances(candidates) > clearance
            ok &= np.hypot(candidates[:, 0] - x, candidates[:, 1] - y) >= cfg.min_target_distance
            hits = np.flatnonzero(ok)[:16]  # the first clear one is taken: check a few
            if hits.size and relax < 2:
                hits = hits[self._paths_clear(x, y, candidates[hits], skip_start=relax == 1)]
            if hits.size:
                tx, ty = candidates[hits[0]]
                return float(tx), float(ty)
        return None

    def _paths_clear(
        self,
        x: float,
        y: float,
        targets: npt.NDArray[np.float64],
        *,
        skip_start: bool = False,
    ) -> npt.NDArray[np.bool_]:
        """For each target, whether the robot's footprint can drive straight to it from (x, y).

        No obstacle may touch the footprint along the whole way, and between 0.2 m after the
        start and the goal radius before the target ``path_margin`` more is kept on each side.
        ``skip_start``: the way's first footprint radius is not checked (the robot is there).
        """
        if not self.config.spawn_clear_path or not self.arena.obstacles:
            return np.ones(len(targets), dtype=bool)
        t = np.linspace(0.0, 1.0, _PATH_SAMPLES)
        delta = targets - np.array([x, y])
        points = np.array([x, y]) + t[None, :, None] * delta[:, None, :]  # (K, S, 2)
        clear = self.arena.clearances(points.reshape(-1, 2), walls=False).reshape(len(targets), -1)
        s = t[None, :] * np.hypot(delta[:, 0], delta[:, 1])[:, None]
        inner = (s > 0.2) & (s < s[:, -1:] - self.config.goal_radius)
        radius = self.bridge.robot_radius
        width = np.where(inner, radius + self.config.path_margin, radius)
        if skip_start:
            width = np.where(s < radius, -np.inf, width)
        result: npt.NDArray[np.bool_] = np.all(clear > width, axis=1)
        return result

    def step(self, action: Action) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold ``action`` for one control period; returns the Gymnasium 5-tuple."""
        if self._state is None or self._done:
            raise RuntimeError("call reset() before step() (the episode is over or not started)")
        twist = self._twist(action)
        cfg = self.config
        previous = self._state
        try:
            state = self.bridge.step(*twist)
        except EpisodeInterrupted as exc:  # the bridge stopped the base: truncate, say why
            return self._interrupted(exc, previous)
        self._state = state
        self._steps += 1
        distance, angle = self._relative(state)
        goal = distance <= cfg.goal_radius
        collided = state.collided
        reward = self._reward(goal, collided, distance, abs(angle))
        self._d_prev = distance
        terminated = goal or collided
        truncated = False  # the episode limit is a TimeLimit wrapper's (see truncate)
        self._done = terminated or truncated
        obs = self._observe(state, distance, angle, goal)
        info = self._info(distance, angle, goal, collided)
        if self._done:  # how the episode ended, for logs and success rates
            self.bridge.halt()  # nobody drives until the next episode
            info["outcome"] = "goal" if goal else "collision" if collided else "timeout"
            self._ended(info["outcome"])
        return obs, reward, terminated, truncated, info

    def _twist(self, action: Action) -> tuple[float, float]:
        """The ``(linear, angular)`` command of ``action`` (``ValueError`` if it is none)."""
        if isinstance(self.action_space, gym.spaces.Discrete):
            if not self.action_space.contains(action):
                raise ValueError(
                    f"action must be 0 (forward), 1 (left) or 2 (right), got {action!r}"
                )
            return self._twists[int(action)]
        pair = np.asarray(action, dtype=np.float64).reshape(-1)
        if pair.shape != (2,) or not np.isfinite(pair).all():
            raise ValueError(f"action must be a finite (linear, angular) pair, got {action!r}")
        low, high = self.action_space.low, self.action_space.high
        linear, angular = np.clip(pair, low, high)
        return float(linear), float(angular)

    def _ended(self, outcome: str) -> None:
        """Count the episode, and tell operators through the bridge's status."""
        self._episodes += 1
        self._outcomes.append(outcome)
        self.bridge.annotate(
            episode=self._episodes,
            last_outcome=outcome,
            recent_success=f"{self._outcomes.count('goal') / len(self._outcomes):.2f}",
        )

    def _interrupted(
        self, exc: EpisodeInterrupted, previous: RobotState
    ) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]:
        """The step's result when the bridge stopped the base (e-stop, lost odometry,
        geofence): truncated, no reward, ``info["outcome"] = "interrupted"`` and the reason."""
        state = exc.state if exc.state is not None else previous
        self._state = state
        self._steps += 1
        self._done = True
        distance, angle = self._relative(state)
        info = self._info(distance, angle, False, False)
        info.update(outcome="interrupted", interruption=exc.reason, message=str(exc))
        self._ended("interrupted")
        return self._observe(state, distance, angle, False), 0.0, False, True, info

    def truncate(self) -> dict[str, Any]:
        """End the running episode here because a time limit cut it (``fedclient.task.TimeLimit``
        calls this after the step it truncated); returns the info entries of that episode end.
        The base is halted as at every other episode end. An episode that had already ended by
        itself (an interruption truncates too) keeps its own outcome: nothing is returned."""
        if self._done:
            return {}
        self._done = True
        self.bridge.halt()
        self._ended("timeout")
        return {"outcome": "timeout"}

    def render(self) -> npt.NDArray[np.uint8] | None:
        """``rgb_array``: a top-down picture from the bridge; ``human``: the GUI shows it."""
        if self.render_mode == "rgb_array":
            return self.bridge.render_rgb()
        return None

    def close(self) -> None:
        """Close the bridge if this environment built it; safe to call twice."""
        if self._owns_bridge:
            self.bridge.close()
        super().close()

    # -- the paper's quantities ----------------------------------------------------------------

    def _reward(self, goal: bool, collided: bool, distance: float, angle: float) -> float:
        cfg = self.config
        if goal:
            return cfg.goal_reward
        if collided:
            return cfg.collision_reward
        reference = self._d0 if cfg.progress_reference == "initial" else self._d_prev
        if distance < reference - cfg.progress_tolerance and angle < self._a0:
            return cfg.progress_reward
        return cfg.step_reward

    def _relative(self, state: RobotState) -> tuple[float, float]:
        dx, dy = self._target[0] - state.x, self._target[1] - state.y
        return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - state.yaw)

    def _observe(self, state: RobotState, distance: float, angle: float, goal: bool) -> Observation:
        values = [state.x, state.y, *self._target, angle, distance, 1.0 if goal else 0.0]
        if self.config.range_rays:
            values.extend(state.ranges or ())
        if self.config.observe_velocity:
            values += [state.linear, state.angular]
        obs: Observation = np.clip(
            np.asarray(values, dtype=np.float32) / self._scale, self._low, self._high
        )
        return obs

    def _info(self, distance: float, angle: float, goal: bool, collided: bool) -> dict[str, Any]:
        return {
            "distance": distance,
            "angle": angle,
            "is_success": goal,
            "collision": collided,
            "steps": self._steps,
            "target": self._target,
        }

    @property
    def target(self) -> tuple[float, float]:
        """The current target position ``(x, y)``."""
        return self._target


def _action_space(cfg: NavigationConfig) -> gym.spaces.Discrete | gym.spaces.Box:
    """``Discrete(3)``, or the box of ``(linear, angular)`` commands (see ``actions``)."""
    if cfg.actions == "discrete":
        return gym.spaces.Discrete(3)
    low = np.array([-cfg.reverse_speed, -cfg.turn_speed], dtype=np.float32)
    high = np.array([cfg.forward_speed, cfg.turn_speed], dtype=np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


def _check_bridge(bridge: RobotBridge, cfg: NavigationConfig) -> None:
    """The bridge's world must agree with the task's configuration."""
    problems = []
    if abs(bridge.period - cfg.control_period) > 1e-9:
        problems.append(
            f"control_period={cfg.control_period} but the bridge's period is {bridge.period}"
        )
    if len(bridge.range_angles) != cfg.range_rays:
        problems.append(
            f"range_rays={cfg.range_rays} but the bridge has "
            f"{len(bridge.range_angles)} range readings"
        )
    elif cfg.range_rays and abs(bridge.range_max - cfg.range_max) > 1e-9:
        problems.append(f"range_max={cfg.range_max} but the bridge's is {bridge.range_max}")
    if bridge.arena is not None and abs(bridge.arena.size - cfg.arena_size) > 1e-9:
        problems.append(
            f"arena_size={cfg.arena_size} but the bridge's arena is {bridge.arena.size} m"
        )
    if cfg.forward_speed > bridge.max_linear:
        problems.append(
            f"forward_speed={cfg.forward_speed} exceeds the bridge's max_linear {bridge.max_linear}"
        )
    if cfg.actions == "continuous" and cfg.reverse_speed > bridge.max_linear:
        problems.append(
            f"reverse_speed={cfg.reverse_speed} exceeds the bridge's max_linear {bridge.max_linear}"
        )
    if cfg.turn_speed > bridge.max_angular:
        problems.append(
            f"turn_speed={cfg.turn_speed} exceeds the bridge's max_angular {bridge.max_angular}"
        )
    if problems:
        raise ValueError("task config and bridge disagree: " + "; ".join(problems))
