"""One end-to-end learning check: a short run on CartPole-v1 clearly beats a random policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from fedclient.learner import mean_return
from fedclient.learner.ddqn import DQNAgent, DQNConfig, evaluate, train


def _random_policy_return(env: gym.Env[np.ndarray, int], episodes: int) -> float:
    rng = np.random.default_rng(0)
    total = 0.0
    for episode in range(episodes):
        env.reset(seed=10_000 + episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(rng.integers(2)))
            total += float(reward)
            done = terminated or truncated
    return total / episodes


@pytest.mark.slow
def test_short_cartpole_run_beats_random() -> None:
    """6,000 steps with a smaller net than the paper's (speed); seeds 0-3 all evaluate at
    185-313 here, a random policy at about 22."""
    env = gym.make("CartPole-v1")
    config = DQNConfig(
        hidden_sizes=(64, 64),
        burn_in=500,
        learn_every=1,
        target_sync_every=200,
        epsilon_schedule="linear",
        epsilon_decay_steps=3_000,
        seed=0,
    )
    agent = DQNAgent.for_env(env, config)
    train(env, agent, steps=6_000, seed=0)
    trained = mean_return(evaluate(env, agent, 10, seed=1_000))
    random = _random_policy_return(env, 20)
    env.close()
    assert random < 40
    assert trained > max(120.0, 4 * random)
