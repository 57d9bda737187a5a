"""The navigation task's continuous-action variant: ``[task] actions = "continuous"``.

The action is a ``(linear, angular)`` velocity pair in a box within the bridge's limits; the
task's bridge interaction (step, halt at every episode end, recover on a base that cannot
reset) is the discrete task's, so the same safety layer applies.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.passive_env_checker import env_reset_passive_checker, env_step_passive_checker

from bridges import make_bridge
from fedclient.task import NavigationConfig, NavigationEnv, TimeLimit

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridges"))
from kinematic import KinematicBridge

CONTINUOUS = NavigationConfig(actions="continuous")


def test_the_action_is_a_box_of_the_task_speeds() -> None:
    cfg = NavigationConfig(actions="continuous", reverse_speed=0.2, forward_speed=0.6)
    with NavigationEnv(config=cfg) as env:
        space = env.action_space
        assert isinstance(space, gym.spaces.Box) and space.dtype == np.float32
        np.testing.assert_allclose(space.low, [-0.2, -cfg.turn_speed])
        np.testing.assert_allclose(space.high, [0.6, cfg.turn_speed])
        assert env.observation_space.shape == (7,)  # the paper's observation is unchanged


def test_driving_straight_at_the_target_reaches_it() -> None:
    with NavigationEnv(config=CONTINUOUS) as env:
        env.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.0, 0.0)})
        steps = 0
        terminated = truncated = False
        while not (terminated or truncated) and steps < 30:
            _, reward, terminated, truncated, info = env.step(np.array([0.5, 0.0]))
            steps += 1
        assert terminated and not truncated and reward == CONTINUOUS.goal_reward
        assert info["outcome"] == "goal" and 5 <= steps <= 12


def test_a_slower_command_moves_the_robot_proportionally_less() -> None:
    moved = []
    for linear in (0.5, 0.25):
        with NavigationEnv(config=CONTINUOUS) as env:
            env.reset(seed=0, options={"robot_pose": (0.0, 0.0, 0.0), "target": (1.5, 1.5)})
            for _ in range(5):
                obs, *_ = env.step(np.array([linear, 0.0], dtype=np.float32))
            moved.append(float(obs[0]))
    assert moved[0] == pytest.approx(2 * moved[1], rel=0.1)
    assert moved[0] == pytest.approx(0.5, abs=0.08)  # 5 periods of 0.2 s at 0.5 m/s


def test_commands_outside_the_box_are_clipped_to_it() -> None:
    with KinematicBridge() as bridge:
        env = NavigationEnv(bridge, config=CONTINUOUS)
        env.reset(seed=0)
        env.step(np.array([5.0, -9.0]))
        assert bridge.last_command == (CONTINUOUS.forward_speed, -CONTINUOUS.turn_speed)
        env.step(np.array([-1.0, 0.3]))  # no reverse_speed: backwards is refused, turning kept
        assert bridge.last_command == pytest.approx((0.0, 0.3))


@pytest.mark.parametrize("action", [np.array([0.1]), np.array([math.nan, 0.0]), 1])
def test_a_malformed_action_is_refused_and_sends_nothing(action: object) -> None:
    with KinematicBridge() as bridge:
        env = NavigationEnv(bridge, config=CONTINUOUS)
        env.reset(seed=0)
        with pytest.raises(ValueError, match="linear, angular"):
            env.step(action)
        assert bridge.state().stamp == 0.0  # no control period went by


def test_every_episode_end_halts_the_base_as_in_the_discrete_task() -> None:
    with KinematicBridge() as bridge:
        env = TimeLimit(NavigationEnv(bridge, config=CONTINUOUS), max_episode_steps=3)
        env.reset(seed=0)
        for _ in range(3):
            *_, truncated, info = env.step(np.array([0.3, 0.2]))
        assert truncated and info["outcome"] == "timeout"
        assert bridge.last_command == (0.0, 0.0)  # halted at the time limit


def test_speeds_beyond_the_bridge_limits_are_refused() -> None:
    with make_bridge("sim", max_linear=0.5) as bridge:
        cfg = NavigationConfig(actions="continuous", reverse_speed=0.8)
        with pytest.raises(ValueError, match=r"reverse_speed=0\.8 exceeds"):
            NavigationEnv(bridge, config=cfg)


@pytest.mark.parametrize(("key", "value"), [("actions", "joystick"), ("reverse_speed", -0.1)])
def test_bad_values_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        NavigationConfig.from_mapping({key: value})


def test_gymnasium_passive_checks_pass_on_random_actions() -> None:
    """Gymnasium's own checks of every reset and step (``check_env`` would also demand that a
    step after a seeded reset be bit-identical whatever ran before, which PyBullet is not:
    the discrete task passes that check only for its three particular twists)."""
    with NavigationEnv(config=CONTINUOUS) as env:
        env.action_space.seed(0)
        env_reset_passive_checker(env, seed=0)
        for _ in range(40):
            obs, *_, terminated, truncated, _ = env_step_passive_checker(
                env, env.action_space.sample()
            )
            assert obs in env.observation_space
            if terminated or truncated:
                env.reset()
