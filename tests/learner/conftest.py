"""Shared fixtures of the learner tests: a tiny deterministic environment."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    """One intra-op thread, as on the robots: tiny matmuls only lose from a second thread, and
    on a loaded 2-core machine OpenMP spinning makes them 10-20x slower."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


class Corridor(gym.Env[np.ndarray, Any]):
    """Walk right along ``length`` cells to the goal; left is a wall.

    Observation: one-hot of the position (float32). Actions: 0 left, 1 right. Reward: +1 on
    reaching the last cell (terminated, outcome "goal"), -0.01 otherwise. After ``time_limit``
    steps the episode is truncated (outcome "timeout"). The last step's info also carries
    ``is_success``. Starts at cell 0, no randomness.
    """

    def __init__(self, length: int = 5, time_limit: int = 20) -> None:
        self.length = length
        self.time_limit = time_limit
        self.observation_space = spaces.Box(0.0, 1.0, shape=(length,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.position = 0
        self.elapsed = 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.length, dtype=np.float32)
        obs[self.position] = 1.0
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.position, self.elapsed = 0, 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.elapsed += 1
        self.position = max(0, self.position + (1 if action == 1 else -1))
        terminated = self.position == self.length - 1
        truncated = not terminated and self.elapsed >= self.time_limit
        outcome = "goal" if terminated else "timeout" if truncated else None
        info = {} if outcome is None else {"outcome": outcome, "is_success": terminated}
        return self._obs(), 1.0 if terminated else -0.01, terminated, truncated, info


@pytest.fixture
def corridor() -> Corridor:
    return Corridor()
