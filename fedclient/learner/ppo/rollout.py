"""The on-policy rollout: what PPO collects between updates, and its GAE advantages.

Each step stores the observation (as the environment gave it, and normalised as the policy saw
it), the action as drawn (before any
clipping to the action space), its log-probability, the value estimate and the reward, and
whether the episode ended after it. A time-limit truncation is not a terminal state: the
value of the observation it cut at is folded into that step's reward (``r + gamma * V(s')``),
and the episode's end stops the advantage recursion either way (Pardo et al. 2018; the rule
Stable-Baselines3 follows).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]


class RolloutBatch(NamedTuple):
    """A whole rollout with its advantages and returns; first axis: time."""

    obs: FloatArray
    actions: FloatArray
    """Discrete: the action index as a float, shape (T,); Box: (T, action_dim)."""
    log_probs: FloatArray
    values: FloatArray
    advantages: FloatArray
    returns: FloatArray
    """``advantages + values``: the value targets."""


class Rollout:
    """Up to ``capacity`` steps of one policy, preallocated."""

    def __init__(self, capacity: int, obs_dim: int, action_shape: tuple[int, ...]) -> None:
        self.capacity = capacity
        self.raw_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, *action_shape), dtype=np.float32)
        self.log_probs = np.zeros(capacity, dtype=np.float32)
        self.values = np.zeros(capacity, dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.ends = np.zeros(capacity, dtype=np.float32)
        self.size = 0

    @property
    def full(self) -> bool:
        return self.size >= self.capacity

    def add(
        self,
        raw_obs: FloatArray,
        obs: FloatArray,
        action: npt.ArrayLike,
        log_prob: float,
        value: float,
        reward: float,
        episode_ended: bool,
    ) -> None:
        """Store one step (``reward`` already including a truncation's bootstrap)."""
        if self.full:
            raise ValueError("the rollout is full: learn from it first")
        i = self.size
        self.raw_obs[i] = raw_obs
        self.obs[i] = obs
        self.actions[i] = action
        self.log_probs[i] = log_prob
        self.values[i] = value
        self.rewards[i] = reward
        self.ends[i] = episode_ended
        self.size += 1

    def clear(self) -> None:
        self.size = 0

    def batch(self, last_value: float, gamma: float, gae_lambda: float) -> RolloutBatch:
        """The stored steps with GAE(gamma, lambda) advantages; ``last_value`` is V of the
        observation after the last step (ignored when that step ended its episode)."""
        n = self.size
        values, rewards, ends = self.values[:n], self.rewards[:n], self.ends[:n]
        advantages = gae(rewards, values, ends, last_value, gamma, gae_lambda)
        return RolloutBatch(
            obs=self.obs[:n].copy(),
            actions=self.actions[:n].copy(),
            log_probs=self.log_probs[:n].copy(),
            values=values.copy(),
            advantages=advantages,
            returns=advantages + values,
        )


def gae(
    rewards: FloatArray,
    values: FloatArray,
    ends: FloatArray,
    last_value: float,
    gamma: float,
    gae_lambda: float,
) -> FloatArray:
    """Generalised advantage estimates (Schulman et al. 2016) of one stream of steps.

    ``ends[t]`` is 1 where the episode ended after step ``t``: nothing after it is
    discounted into step ``t`` (a truncation's bootstrap is already in ``rewards[t]``).
    """
    n = len(rewards)
    advantages = np.zeros(n, dtype=np.float32)
    running = 0.0
    for t in range(n - 1, -1, -1):
        going_on = 1.0 - float(ends[t])
        next_value = last_value if t == n - 1 else float(values[t + 1])
        delta = float(rewards[t]) + gamma * next_value * going_on - float(values[t])
        running = delta + gamma * gae_lambda * going_on * running
        advantages[t] = running
    return advantages
