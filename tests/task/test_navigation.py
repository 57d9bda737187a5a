"""The navigation task: every reward case with scripted motions in the real simulator,
determinism, spawn validity, configuration, Gymnasium conformance and registration."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fedclient
from bridges import Pose2D, RobotBridge, RobotState, make_bridge
from fedclient.learner.episodes import play
from fedclient.task import (
    MAX_EPISODE_STEPS,
    NAVIGATION_ID,
    NavigationConfig,
    NavigationEnv,
    TimeLimit,
)
from fedclient.task.navigation import FORWARD, LEFT, RIGHT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridges"))
from kinematic import KinematicBridge

PAPER = NavigationConfig.paper()


@pytest.fixture
def env() -> Iterator[NavigationEnv]:
    e = NavigationEnv(config=PAPER)
    yield e
    e.close()


def _run(
    env: gym.Env[Any, Any], actions: list[int]
) -> list[tuple[float, bool, bool, dict[str, Any]]]:
    out = []
    for a in actions:
        _, reward, terminated, truncated, info = env.step(a)
        out.append((float(reward), terminated, truncated, info))
        if terminated or truncated:
            break
    return out


# -- the reward function, case by case, in the real simulator -----------------------------------


def test_driving_into_a_wall_is_minus_one_and_terminates(env: NavigationEnv) -> None:
    env.reset(seed=0, options={"robot_pose": (1.3, 0.0, 0.0), "target": (-1.5, 0.0)})
    steps = _run(env, [FORWARD] * 20)
    reward, terminated, truncated, info = steps[-1]
    assert reward == PAPER.collision_reward == -1.0
    assert terminated and not truncated
    assert info["collision"] and not info["is_success"]
    assert len(steps) > 2, "collided before reaching the wall"
    assert all(r == PAPER.step_reward for r, *_ in steps[:-1])  # moving away from the target


def test_driving_to_the_target_is_plus_one_and_terminates(env: NavigationEnv) -> None:
    obs, _ = env.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.0, 0.0)})
    assert obs[6] == 0.0
    steps = _run(env, [FORWARD] * 20)
    reward, terminated, truncated, info = steps[-1]
    assert reward == PAPER.goal_reward == 1.0
    assert terminated and not truncated
    assert info["is_success"] and not info["collision"]
    assert info["distance"] <= PAPER.goal_radius
    assert 5 <= len(steps) <= 12


def test_terminal_observation_has_the_goal_flag(env: NavigationEnv) -> None:
    env.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (0.8, 0.0)})
    for _ in range(20):
        obs, _, terminated, _, info = env.step(FORWARD)
        if terminated:
            break
    assert info["is_success"]
    assert obs[6] == 1.0


def test_closer_and_better_aligned_than_at_the_start_is_plus_point_one(env: NavigationEnv) -> None:
    # Target 0.6 rad to the robot's right: turn right twice, then drive towards it.
    env.reset(seed=0, options={"robot_pose": (-1.2, 0.0, 0.6), "target": (0.2, 0.0)})
    turning = _run(env, [RIGHT, RIGHT])
    assert all(abs(info["angle"]) < 0.6 for *_, info in turning)
    driving = _run(env, [FORWARD] * 5)
    assert [r for r, *_ in driving] == [PAPER.progress_reward] * 5 == [0.1] * 5
    assert all(not t and not tr for _, t, tr, _ in driving)


def test_turning_away_from_the_target_is_minus_point_zero_one(env: NavigationEnv) -> None:
    env.reset(seed=0, options={"robot_pose": (-1.2, 0.0, 0.3), "target": (0.2, 0.0)})
    steps = _run(env, [LEFT] * 3)
    assert [r for r, *_ in steps] == [PAPER.step_reward] * 3 == [-0.01] * 3


def test_moving_away_while_better_aligned_is_still_minus_point_zero_one(env: NavigationEnv) -> None:
    # Facing away (angle ~pi): turning left improves the angle but not the distance.
    env.reset(seed=0, options={"robot_pose": (0.0, 0.0, math.pi - 0.5), "target": (1.5, 0.0)})
    steps = _run(env, [FORWARD] * 3)
    assert [r for r, *_ in steps] == [-0.01] * 3
    assert all(info["distance"] > 1.5 for *_, info in steps)


def test_rotating_in_place_after_approaching_keeps_earning_with_initial_reference() -> None:
    """The first-step reference (the paper) vs the previous-step variant it compared against."""
    options = {"robot_pose": (-1.2, 0.0, 0.0), "target": (0.3, 1.0)}  # 0.59 rad to the left
    script = [LEFT, LEFT] + [FORWARD] * 4 + [RIGHT, LEFT, RIGHT, LEFT]
    results = {}
    for reference in ("initial", "previous"):
        with NavigationEnv(config=NavigationConfig(progress_reference=reference)) as e:
            _, info0 = e.reset(seed=0, options=options)
            steps = _run(e, script)
            results[reference] = steps
            d_prev, a0 = info0["distance"], abs(info0["angle"])
            for reward, _, _, info in steps:
                ref = info0["distance"] if reference == "initial" else d_prev
                closer = info["distance"] < ref - e.config.progress_tolerance
                better = closer and abs(info["angle"]) < a0
                assert reward == (0.1 if better else -0.01)
                d_prev = info["distance"]
    rotations_initial = [r for r, *_ in results["initial"][6:]]
    assert rotations_initial == [0.1] * 4  # still closer than at the start, still aligned
    assert [r for r, *_ in results["initial"]] != [r for r, *_ in results["previous"]]


_MIRRORED = {FORWARD: FORWARD, LEFT: RIGHT, RIGHT: LEFT}


@pytest.mark.parametrize(
    ("yaw", "target", "script"),
    [
        (0.0, (0.0, 1.5), [LEFT] * 3),  # target on the left, turn towards it
        (0.0, (-1.5, 0.2), [LEFT] * 4),  # target behind, turn the long way round
        (0.3, (1.2, 0.9), [RIGHT] * 2),  # turn away from it
        (0.0, (1.0, 0.9), [LEFT] * 2 + [FORWARD] * 3),  # turn, then drive: real progress
    ],
)
def test_a_motion_and_its_mirror_image_earn_the_same_rewards(
    env: NavigationEnv, yaw: float, target: tuple[float, float], script: list[int]
) -> None:
    """Mirrored about the robot's x axis (y, yaw and the turn direction flipped), a motion's
    distances and |angles| are the same in the paper's kinematics: so must be its rewards,
    although the simulated base slips differently when it turns the other way."""
    rewards = []
    for side in (1.0, -1.0):
        env.reset(
            seed=0,
            options={"robot_pose": (0.0, 0.0, side * yaw), "target": (target[0], side * target[1])},
        )
        actions = script if side > 0 else [_MIRRORED[a] for a in script]
        rewards.append([r for r, *_ in _run(env, actions)])
    assert rewards[0] == rewards[1]
    assert len(rewards[0]) == len(script)


def test_a_turn_in_place_earns_no_progress_either_way(env: NavigationEnv) -> None:
    # One in-place turn towards the target, over random spawns: the distance is unchanged
    # (but for wheel slip) and the paper's rule then pays the step reward, on both sides.
    seen: dict[int, set[float]] = {LEFT: set(), RIGHT: set()}
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        if abs(obs[4]) < 0.4:  # already roughly facing the target
            continue
        action = LEFT if obs[4] > 0 else RIGHT
        seen[action].add(float(env.step(action)[1]))
    assert seen[LEFT] == seen[RIGHT] == {PAPER.step_reward}


def test_the_progress_tolerance_is_validated() -> None:
    with pytest.raises(ValueError, match="progress_tolerance"):
        NavigationConfig(progress_tolerance=0.1)  # the whole forward step (0.5 m/s x 0.2 s)
    with pytest.raises(ValueError, match="progress_tolerance"):
        NavigationConfig(progress_tolerance=-0.01)
    assert NavigationConfig(progress_tolerance=0.0).progress_tolerance == 0.0


def test_goal_takes_precedence_over_a_simultaneous_collision(env: NavigationEnv) -> None:
    env.reset(seed=0)
    assert env._reward(goal=True, collided=True, distance=0.0, angle=0.0) == 1.0
    assert env._reward(goal=False, collided=True, distance=0.0, angle=0.0) == -1.0


def test_the_time_limit_truncates_and_tells_the_task_its_episode_ended() -> None:
    with TimeLimit(NavigationEnv(), max_episode_steps=5) as e:
        e.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.5, 1.5)})
        steps = _run(e, [LEFT] * 10)
        assert len(steps) == 5
        assert [tr for _, _, tr, _ in steps] == [False] * 4 + [True]
        assert not any(t for _, t, _, _ in steps)
        assert "outcome" not in steps[3][3] and steps[4][3]["outcome"] == "timeout"
        # the task knows: the episode is over until the next reset
        with pytest.raises(RuntimeError, match="reset"):
            e.unwrapped.step(LEFT)
        e.reset(seed=1)
        assert len(_run(e, [LEFT] * 3)) == 3


def test_the_task_alone_sets_no_episode_limit() -> None:
    with NavigationEnv() as e:
        e.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.5, 1.5)})
        steps = _run(e, [LEFT] * 250)  # turning on the spot: no goal, no collision
        assert len(steps) == 250 and not any(tr for _, _, tr, _ in steps)


def test_step_before_reset_is_an_error(env: NavigationEnv) -> None:
    with pytest.raises(RuntimeError, match="reset"):
        env.step(FORWARD)


def test_invalid_action_is_refused(env: NavigationEnv) -> None:
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(3)


# -- observation -------------------------------------------------------------------------------


def test_observation_is_the_papers_seven_values(env: NavigationEnv) -> None:
    assert env.observation_space.shape == (7,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Discrete(3)
    obs, info = env.reset(seed=0, options={"robot_pose": (-1.0, 0.5, 0.0), "target": (1.0, 1.5)})
    state = env.bridge.state()
    assert obs.dtype == np.float32
    assert obs[:4] == pytest.approx([state.x, state.y, 1.0, 1.5], abs=1e-5)
    assert obs[5] == pytest.approx(math.hypot(2.0, 1.0), abs=1e-5)
    assert obs[4] == pytest.approx(math.atan2(1.0, 2.0), abs=1e-5)  # target to the left: > 0
    assert obs[6] == 0.0
    assert info["distance"] == pytest.approx(obs[5], abs=1e-5)


def test_normalised_observations_lie_in_unit_range() -> None:
    with NavigationEnv(config=NavigationConfig(normalize_observations=True)) as e:
        e.reset(seed=1)
        for _ in range(30):
            obs, _, terminated, truncated, _ = e.step(e.action_space.sample())
            assert np.all(np.abs(obs) <= 1.25)
            assert obs in e.observation_space
            if terminated or truncated:
                e.reset()


def test_range_rays_extend_the_observation() -> None:
    config = NavigationConfig(range_rays=16, range_max=2.0, normalize_observations=True)
    with NavigationEnv(config=config) as e:
        assert e.observation_space.shape == (23,)
        obs, _ = e.reset(seed=2)
        ranges = e.bridge.state().ranges
        assert ranges is not None
        assert obs[7:] == pytest.approx(np.asarray(ranges) / 2.0, abs=1e-5)
        assert np.all(obs[7:] <= 1.0)
        assert np.any(obs[7:] < 1.0)  # something is within range in the default arena
        check_env(e, skip_render_check=True)


# -- spawning and determinism ------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["default", "maze", "random"])
def test_spawns_are_valid_over_many_seeds(layout: str) -> None:
    with NavigationEnv(bridge_options={"layout": layout, "layout_seed": 4}) as e:
        clearance = e.bridge.robot_radius + e.config.spawn_margin
        for seed in range(150):
            _, info = e.reset(seed=seed)
            state = e.bridge.state()
            tx, ty = e.target
            assert e.arena.is_free(state.x, state.y, clearance)
            assert e.arena.is_free(tx, ty, clearance)
            assert info["distance"] >= e.config.min_target_distance
            assert _straight_way_is_free(e, state.x, state.y, tx, ty)
            assert not state.collided
            if seed % 15 == 0:  # and nothing is touched once physics runs
                assert not e.bridge.step(0.0, 0.0).collided


def _straight_way_is_free(env: NavigationEnv, x: float, y: float, tx: float, ty: float) -> bool:
    return all(
        env.arena.is_free(x + (tx - x) * k / 100, y + (ty - y) * k / 100, env.bridge.robot_radius)
        for k in range(101)
    )


def test_without_clear_path_targets_may_hide_behind_obstacles() -> None:
    config = NavigationConfig(spawn_clear_path=False)
    with NavigationEnv(config=config) as e:
        blocked = 0
        for seed in range(60):
            e.reset(seed=seed)
            state = e.bridge.state()
            blocked += not _straight_way_is_free(e, state.x, state.y, *e.target)
    assert 10 <= blocked <= 50  # about half of random pairs in the default arena


def test_same_seed_same_episode() -> None:
    def episode(env: NavigationEnv, seed: int) -> list[np.ndarray]:
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        trace = [obs]
        for a in rng.integers(0, 3, size=60):
            obs, reward, terminated, truncated, _ = env.step(int(a))
            trace.append(np.append(obs, float(reward)))
            if terminated or truncated:
                break
        return trace

    with NavigationEnv() as a, NavigationEnv() as b:
        first = episode(a, 11)
        episode(a, 12)  # unrelated history on one of them
        for x, y in zip(episode(a, 11), episode(b, 11), strict=True):
            assert np.array_equal(x, y)
        for x, y in zip(first, episode(b, 11), strict=True):
            assert np.array_equal(x, y)


def test_different_seeds_give_different_spawns(env: NavigationEnv) -> None:
    starts = {tuple(env.reset(seed=s)[0][:4].round(3)) for s in range(10)}
    assert len(starts) == 10


# -- configuration -------------------------------------------------------------------------------


def test_defaults_are_the_papers_but_the_goal_reward() -> None:
    c = NavigationConfig()
    rewards = (c.goal_reward, c.collision_reward, c.progress_reward, c.step_reward)
    assert rewards == (10.0, -1.0, 0.1, -0.01)
    assert c.progress_reference == "initial" and c.progress_tolerance == 0.01
    assert not c.normalize_observations and c.range_rays == 0
    paper = NavigationConfig.paper()
    assert (paper.goal_reward, paper.collision_reward, paper.progress_reward) == (1.0, -1.0, 0.1)
    assert paper.step_reward == -0.01
    assert NavigationConfig.paper(arena_size=5.0).arena_size == 5.0


def test_the_default_goal_reward_is_paid() -> None:
    with NavigationEnv() as e:
        e.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.0, 0.0)})
        assert _run(e, [FORWARD] * 20)[-1][0] == 10.0


def test_config_from_a_toml_section() -> None:
    c = NavigationConfig.from_mapping({"arena_size": 5, "range_rays": 8})
    assert c.arena_size == 5.0 and isinstance(c.arena_size, float)
    with pytest.raises(ValueError, match="unknown option 'goal_raduis'"):
        NavigationConfig.from_mapping({"goal_raduis": 0.3})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("goal_radius", 0.0),
        ("range_rays", -1),
        ("range_rays", 2.5),
        ("progress_reference", "best"),
        ("forward_speed", "fast"),
        ("normalize_observations", 1),
        ("min_target_distance", 0.1),
        ("step_reward", float("nan")),
    ],
)
def test_bad_config_values_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        NavigationConfig(**{key: value})  # type: ignore[arg-type]


def test_bridge_and_task_must_agree() -> None:
    mismatch = r"control_period=0.2 but the bridge's period is 0.1"
    with make_bridge("sim", period=0.1) as bridge, pytest.raises(ValueError, match=mismatch):
        NavigationEnv(bridge)
    with make_bridge("sim", rays=4) as bridge, pytest.raises(ValueError, match="range_rays=0"):
        NavigationEnv(bridge)
    with pytest.raises(ValueError, match=r"rays.*set by the task config"):
        NavigationEnv(bridge_options={"rays": 8})


def test_a_passed_bridge_is_left_open_for_its_owner() -> None:
    with make_bridge("sim", layout="corridor") as bridge:
        env = NavigationEnv(bridge)
        env.reset(seed=0)
        assert env.arena.name == "corridor"
        env.close()
        assert not bridge.closed


def test_on_a_robot_that_cannot_reset_only_the_target_moves() -> None:
    with KinematicBridge() as bridge:
        env = NavigationEnv(bridge)
        env.reset(seed=0)
        for _ in range(3):
            env.step(FORWARD)
        before = bridge.state()
        obs, info = env.reset(seed=1)
        assert (obs[0], obs[1]) == pytest.approx((before.x, before.y), abs=1e-5)
        assert info["distance"] >= env.config.min_target_distance
        with pytest.raises(ValueError, match="cannot reset"):
            env.reset(options={"robot_pose": (0.0, 0.0, 0.0)})


def test_robot_state_is_used_as_reported() -> None:
    """The task's geometry is computed from the bridge's state, not from the simulator."""
    state = RobotState(
        x=0.0, y=0.0, yaw=math.pi / 2, linear=0.0, angular=0.0, collided=False, stamp=0.0
    )
    with NavigationEnv() as e:
        e.reset(seed=0, options={"target": (0.0, 1.0)})
        distance, angle = e._relative(state)
        assert distance == pytest.approx(1.0)
        assert angle == pytest.approx(0.0)
        assert isinstance(e.bridge, RobotBridge)
        assert state.pose == Pose2D(0.0, 0.0, math.pi / 2)


# -- Gymnasium ----------------------------------------------------------------------------------


def test_check_env_passes(env: NavigationEnv) -> None:
    check_env(env)


def test_gymnasium_make_works_after_importing_fedclient() -> None:
    assert fedclient.task.NAVIGATION_ID == NAVIGATION_ID == "fedrl/Navigation-v0"
    env = gym.make(NAVIGATION_ID)
    try:
        assert isinstance(env.unwrapped, NavigationEnv)
        assert env.unwrapped.config == NavigationConfig()
        check_env(env.unwrapped, skip_render_check=True)  # "human" needs a display
        obs, _ = env.reset(seed=0)
        assert obs in env.observation_space
    finally:
        env.close()
        env.close()


def test_make_passes_options_through() -> None:
    env = gym.make(
        NAVIGATION_ID,
        config={"normalize_observations": True},
        bridge_options={"layout": "maze"},
        render_mode="rgb_array",
        max_episode_steps=50,
    )
    try:
        assert env.spec is not None and env.spec.max_episode_steps == 50
        assert gym.spec(NAVIGATION_ID).max_episode_steps == MAX_EPISODE_STEPS == 200
        task = env.unwrapped
        assert isinstance(task, NavigationEnv) and task.config.normalize_observations
        assert task.arena.name == "maze"
        env.reset(seed=0)
        frame = env.render()
        assert isinstance(frame, np.ndarray) and frame.shape == (320, 320, 3)
    finally:
        env.close()


def test_importing_fedclient_does_not_import_pybullet() -> None:
    code = (
        "import sys, fedclient, gymnasium; gymnasium.spec('fedrl/Navigation-v0'); "
        "print('pybullet' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    assert out.stderr == ""


class _StandingNextToABox(RobotBridge):
    """A base that cannot teleport, standing 0.16 m from a box of the 'default' layout: closer
    than its footprint radius, so no straight way from it clears the box by the full rule."""

    name = "standing"

    def __init__(self) -> None:
        super().__init__(period=0.2, max_linear=1.0, max_angular=3.0)
        from bridges.layouts import make_layout

        self._arena = make_layout("default", size=4.0)

    @property
    def arena(self) -> Any:
        return self._arena

    @property
    def robot_radius(self) -> float:
        return 0.19

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState:
        return self._read_state()

    def _read_state(self) -> RobotState:
        return RobotState(
            x=-0.44, y=-0.39, yaw=0.0, linear=0.0, angular=0.0, collided=False, stamp=0.0
        )

    def _close(self) -> None:
        pass


def test_a_robot_next_to_an_obstacle_still_gets_a_target() -> None:
    # Prepare: the robot cannot move away (a real base), and the full rule finds nothing
    bridge = _StandingNextToABox()
    env = NavigationEnv(bridge, owns_bridge=True)
    assert env.arena.clearance(-0.44, -0.39) < bridge.robot_radius
    env.reset(seed=0)
    assert env._find_target(-0.44, -0.39) is None
    # Execute: episodes from there
    targets = [env.reset(seed=seed)[1]["target"] for seed in range(5)]
    env.close()
    # Assert: every target is in free space, far enough, and reachable straight on once the
    # robot's own footprint is left behind
    for tx, ty in targets:
        assert env.arena.is_free(tx, ty, bridge.robot_radius)
        assert math.hypot(tx + 0.44, ty + 0.39) >= env.config.min_target_distance


def test_the_measured_twist_can_be_observed() -> None:
    env = NavigationEnv(KinematicBridge(), config={"observe_velocity": True}, owns_bridge=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9,) and tuple(obs[7:]) == (0.0, 0.0)
    obs, *_ = env.step(LEFT)
    assert obs[7] == pytest.approx(0.0) and obs[8] == pytest.approx(env.config.turn_speed)
    assert env.observation_space.contains(obs)
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.observation_space.high[8] == pytest.approx(env.bridge.max_angular)
    env.close()


class _FaultyOdometry(KinematicBridge):
    """A base whose driver starts reporting NaN for ``field`` after ``good`` steps."""

    def __init__(self, field: str, good: int) -> None:
        super().__init__(period=0.1)
        self.field, self.good, self.steps = field, good, 0
        self.commands: list[tuple[float, float]] = []
        """Every command the base got: the steps' and the halts' zeros."""

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        self.commands.append((linear, angular))
        self.steps += 1
        state = super()._step(linear, angular, timeout)
        if state is None or self.steps <= self.good:
            return state
        changed: dict[str, Any] = {self.field: math.nan}
        return dataclasses.replace(state, **changed)

    def _halt(self) -> None:
        self.commands.append((0.0, 0.0))


@pytest.mark.parametrize("field", ["x", "yaw", "linear"])
def test_a_non_finite_state_stops_the_base_and_ends_the_episode(field: str) -> None:
    # Prepare: a base whose odometry goes NaN on its third step
    bridge = _FaultyOdometry(field, good=2)
    with NavigationEnv(bridge, NavigationConfig(control_period=0.1), owns_bridge=True) as env:
        env.reset(seed=0, options={"target": (5.0, 0.0)})
        bridge.commands.clear()
        # Execute: drive towards the target
        results = [env.step(FORWARD) for _ in range(3)]
    obs, reward, terminated, _, info = results[-1]
    # Assert: the third step ended the episode as an interruption, the base got zero right
    # after the bad state, and no NaN reached the observation
    assert [r[3] for r in results] == [False, False, True]
    assert not terminated and reward == 0.0
    assert info["interruption"] == "feedback_invalid" and field in info["message"]
    assert np.isfinite(obs).all()
    assert bridge.commands[:3] == [(0.5, 0.0)] * 3
    assert bridge.commands[3] == (0.0, 0.0)


def test_the_end_of_a_step_budget_ends_the_episode_in_the_task() -> None:
    # Prepare: a base far from its target; a budget of 5 steps (``train --steps``)
    bridge = _FaultyOdometry("x", good=10**6)  # (never faulty: it records commands)
    with NavigationEnv(bridge, NavigationConfig(control_period=0.1), owns_bridge=True) as env:
        # Execute (play resets the task: its recovery halts the base first)
        [record] = play(env, lambda obs: FORWARD, steps=5, seed=0)
        commands = list(bridge.commands)
    # Assert: the task recorded the episode's end and halted the base there
    assert record.steps == 5 and record.truncated and record.outcome == "timeout"
    assert commands == [(0.0, 0.0), *[(0.5, 0.0)] * 5, (0.0, 0.0)]
