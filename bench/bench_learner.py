"""Learner throughput: gradient steps/s, greedy actions/s and env-steps/s of a full train loop.

Run: ``python bench/bench_learner.py`` (``--quick`` for a smoke run). Prints one line per
figure; nothing is asserted. The train loop runs on CartPole-v1 and, if the navigation task is
importable, on ``fedrl/Navigation-v0`` (PyBullet), both with the default ``DQNConfig`` (the
paper's network, one gradient step every ``learn_every`` env steps after the burn-in).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from fedclient.learner.ddqn import DQNAgent, DQNConfig, train

PAPER_RUN_STEPS = 800 * 200
"""Upper bound of env steps of one robot's paper-sized run (800 episodes of <= 200 steps)."""


def bench_updates(config: DQNConfig, obs_dim: int, n_actions: int, updates: int) -> float:
    """Gradient steps per second on a buffer of random transitions."""
    agent = DQNAgent((obs_dim,), n_actions, config)
    rng = np.random.default_rng(0)
    for _ in range(max(config.batch_size, 1_000)):
        obs = rng.normal(size=obs_dim)
        agent.replay.add(obs, int(rng.integers(n_actions)), 0.1, obs + 0.01, terminated=False)
    for _ in range(50):  # warm-up
        agent.update(agent.replay.sample(config.batch_size, agent.rng))
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(agent.replay.sample(config.batch_size, agent.rng))
    return updates / (time.perf_counter() - start)


def bench_act(obs_dim: int, n_actions: int, calls: int) -> float:
    """Greedy action selections per second (one observation at a time, as on a robot)."""
    agent = DQNAgent((obs_dim,), n_actions)
    obs = np.zeros(obs_dim, dtype=np.float32)
    start = time.perf_counter()
    for _ in range(calls):
        agent.act(obs, greedy=True)
    return calls / (time.perf_counter() - start)


def bench_train_loop(env: Any, steps: int, config: DQNConfig) -> tuple[float, float, int]:
    """Env steps/s and gradient steps/s of ``train`` for ``steps`` steps, and the updates."""
    agent = DQNAgent.for_env(env, config)
    start = time.perf_counter()
    train(env, agent, steps=steps, seed=0)
    elapsed = time.perf_counter() - start
    return steps / elapsed, agent.updates / elapsed, agent.updates


def _navigation_env() -> Any | None:
    try:
        import fedclient.task  # noqa: F401  (registers fedrl/Navigation-v0)

        return gym.make("fedrl/Navigation-v0")
    except Exception as exc:  # any import or construction failure: report and skip
        print(f"fedrl/Navigation-v0: skipped ({type(exc).__name__}: {exc})")
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few seconds, for smoke tests")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per train loop")
    args = parser.parse_args()
    torch.set_num_threads(1)
    updates, calls, steps = (200, 500, 3_000) if args.quick else (3_000, 5_000, args.steps)
    default = DQNConfig()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, batch 32")
    for label, config in (
        ("paper net, Double DQN, grad clip", default),
        ("paper net, Double DQN, no clip", DQNConfig(max_grad_norm=None)),
        ("paper net, plain DQN, no clip", DQNConfig(max_grad_norm=None, double_dqn=False)),
    ):
        print(f"learn steps/s  ({label}): {bench_updates(config, 7, 3, updates):8.0f}")
    print(f"greedy act/s   (paper net): {bench_act(7, 3, calls):8.0f}")
    envs: list[tuple[str, Any]] = [("CartPole-v1", gym.make("CartPole-v1"))]
    navigation = _navigation_env()
    if navigation is not None:
        envs.append(("fedrl/Navigation-v0", navigation))
    for name, env in envs:
        env_rate, learn_rate, done = bench_train_loop(env, steps, default)
        env.close()
        minutes = PAPER_RUN_STEPS / env_rate / 60
        print(
            f"train loop {name}: {env_rate:7.0f} env-steps/s, {learn_rate:5.0f} learn steps/s "
            f"({done} updates in {steps} steps, learn_every={default.learn_every}); "
            f"a full 800x200-step run at this rate: {minutes:.1f} min per robot-core"
        )


if __name__ == "__main__":
    main()
