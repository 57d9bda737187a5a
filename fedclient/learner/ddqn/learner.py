"""The Double DQN as a :class:`~fedclient.learner.base.Learner` (``[learner] type = "ddqn"``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from fedclient.learner.base import (
    Env,
    EpisodeCallback,
    EpisodeRecord,
    ExportedPolicy,
    Weights,
    check_restored_config,
)
from fedclient.learner.ddqn.agent import DQNAgent
from fedclient.learner.ddqn.checkpoint import load_checkpoint, save_checkpoint
from fedclient.learner.ddqn.config import DQNConfig
from fedclient.learner.ddqn.loop import evaluate, train
from fedclient.learner.ddqn.network import GreedyQPolicy

SHAPE_FIELDS = ("hidden_sizes",)
"""``DQNConfig`` fields that shape the Q-network's weights."""


class DQNLearner:
    """The paper's learner: a :class:`DQNAgent` (Box observations, Discrete actions).

    Its update metric is the exploration rate (``epsilon``), logged with every episode too.
    Its saved state is a DDQN checkpoint (networks, optimiser, replay buffer, RNG, counters);
    restoring it brings back the configuration it was saved with. Options configured
    otherwise are named in a warning, and ``hidden_sizes`` may not differ (see
    :func:`~fedclient.learner.base.check_restored_config`).
    """

    Config = DQNConfig

    def __init__(
        self, observation_space: gym.Space[Any], action_space: gym.Space[Any], config: DQNConfig
    ) -> None:
        self.agent = DQNAgent.for_spaces(observation_space, action_space, config)

    def get_weights(self) -> Weights:
        return self.agent.get_weights()

    def set_weights(self, weights: Mapping[str, npt.ArrayLike]) -> None:
        self.agent.set_weights(weights)

    def train(
        self,
        env: Env,
        *,
        episodes: int | None = None,
        steps: int | None = None,
        seed: int | None = None,
        on_episode: EpisodeCallback | None = None,
    ) -> list[EpisodeRecord]:
        return train(
            env, self.agent, episodes=episodes, steps=steps, seed=seed, on_episode=on_episode
        )

    def evaluate(
        self,
        env: Env,
        episodes: int,
        *,
        seed: int | None = None,
        on_episode: EpisodeCallback | None = None,
    ) -> list[EpisodeRecord]:
        return evaluate(env, self.agent, episodes, seed=seed, on_episode=on_episode)

    def save(self, directory: Path) -> None:
        save_checkpoint(self.agent, directory)

    @property
    def config(self) -> DQNConfig:
        """The options in effect (after :meth:`restore`, those of the saved state)."""
        return self.agent.config

    def restore(self, directory: Path) -> None:
        agent = load_checkpoint(directory).agent
        check_restored_config(self.agent.config, agent.config, fixed=SHAPE_FIELDS, where=directory)
        self.agent = agent

    def metrics(self) -> dict[str, float]:
        return {"epsilon": self.agent.epsilon}

    def set_proximal_anchor(self, weights: Mapping[str, npt.ArrayLike] | None, mu: float) -> None:
        self.agent.set_proximal_anchor(weights, mu)

    def export_policy(self) -> ExportedPolicy:
        return ExportedPolicy(module=GreedyQPolicy(self.agent.online), values="q_values")

    def outputs(self, observations: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """The Q-values of a batch of observations (``fedclient.model_check.OutputProbe``)."""
        return self.agent.q_values(observations)
