"""PPO as a :class:`~fedclient.learner.base.Learner` (``[learner] type = "ppo"``).

Its saved state is two files in the directory it is given: ``ppo.json`` (configuration,
counters, the shuffling RNG, the reward scale, the FedProx ``mu``) and ``ppo.pt`` (tensors
only, loaded with ``weights_only=True``: the networks, the optimiser, the sampling generator,
the normaliser's count and the FedProx anchor). Restoring brings back the configuration it was
saved with (options configured otherwise are named in a warning; ``hidden_sizes`` and
``normalize_observations`` may not differ). No rollout is ever saved: a ``train`` call ends by
learning from what it collected.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch

from fedclient.learner.base import (
    Env,
    EpisodeCallback,
    EpisodeRecord,
    ExportedPolicy,
    Weights,
    check_budget,
    check_positive,
    check_restored_config,
)
from fedclient.learner.episodes import play
from fedclient.learner.ppo.agent import PPOAgent
from fedclient.learner.ppo.config import PPOConfig
from fedclient.learner.ppo.policy import GreedyPolicy
from fedrl.files import write_atomic

FORMAT_VERSION = 1
SHAPE_FIELDS = ("hidden_sizes", "normalize_observations")
"""``PPOConfig`` fields that shape the weights (the normalisation statistics are weights)."""


class PPOLearner:
    """PPO for Box observations and Discrete or 1-D Box actions (see ``fedclient.learner.ppo``).

    Every episode's record carries the mean value estimate and policy entropy over its steps
    and the latest update's figures (``loss``, ``policy_loss``, ``value_loss``, ``approx_kl``,
    ``clip_fraction``, ``explained_variance``); the update metrics are the latest update's.
    """

    Config = PPOConfig

    def __init__(
        self, observation_space: gym.Space[Any], action_space: gym.Space[Any], config: PPOConfig
    ) -> None:
        self.spaces = (observation_space, action_space)
        self.agent = PPOAgent(observation_space, action_space, config)

    @property
    def config(self) -> PPOConfig:
        """The options in effect (after :meth:`restore`, those of the saved state)."""
        return self.agent.config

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
        check_budget(episodes, steps)
        agent = self.agent
        agent.discard_rollout()  # an interrupted call's steps belong to no update
        records = play(
            env,
            agent.act,
            episodes=episodes,
            steps=steps,
            seed=seed,
            observe=agent.observe,
            end_episode=agent.end_episode,
            first_episode=agent.episodes + 1,
            on_episode=on_episode,
        )
        agent.learn()  # the call's last steps: its last episode has ended, nothing to bootstrap
        return records

    def evaluate(
        self,
        env: Env,
        episodes: int,
        *,
        seed: int | None = None,
        on_episode: EpisodeCallback | None = None,
    ) -> list[EpisodeRecord]:
        check_positive("episodes", episodes)
        return play(env, self.agent.act_greedy, episodes=episodes, seed=seed, on_episode=on_episode)

    def metrics(self) -> dict[str, float]:
        last = self.agent.last_update
        return {k: last[k] for k in ("entropy_loss", "approx_kl") if k in last}

    def set_proximal_anchor(self, weights: Mapping[str, npt.ArrayLike] | None, mu: float) -> None:
        self.agent.set_proximal_anchor(weights, mu)

    def outputs(self, observations: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Policy head and value of a batch (``fedclient.model_check.OutputProbe``)."""
        return self.agent.outputs(observations)

    def export_policy(self) -> ExportedPolicy:
        agent = self.agent
        norm = agent.net.obs_norm
        normalisation = None
        if norm is not None:
            normalisation = {
                "kind": "standardise",
                "mean": norm.mean.detach().tolist(),
                "var": norm.var.detach().tolist(),
                "clip": norm.clip,
            }
        return ExportedPolicy(
            module=GreedyPolicy(agent.net, agent.actions),
            values="action_mean" if agent.actions.continuous else "logits",
            normalisation=normalisation,
        )

    # -- checkpoint -----------------------------------------------------------------------------
    def save(self, directory: Path) -> None:
        agent = self.agent
        anchor, mu = agent.proximal_anchor
        tensors = {
            "net": agent.net.state_dict(),
            "optimizer": agent.optimizer.state_dict(),
            "generator": agent.generator.get_state(),
            "anchor": {} if anchor is None else {k: torch.from_numpy(v) for k, v in anchor.items()},
        }
        manifest = {
            "format": FORMAT_VERSION,
            "config": agent.config.to_dict(),
            "steps": agent.steps,
            "episodes": agent.episodes,
            "updates": agent.updates,
            "last_update": agent.last_update,
            "rng": agent.rng.bit_generator.state,
            "reward_scale": agent.reward_scale.state() if agent.reward_scale else None,
            "proximal_mu": mu if anchor is not None else None,
        }
        text = json.dumps(manifest, indent=2)  # fail before writing anything
        write_atomic(directory / "ppo.pt", lambda f: torch.save(tensors, f))
        write_atomic(directory / "ppo.json", lambda f: f.write(text.encode()))

    def restore(self, directory: Path) -> None:
        try:
            manifest = json.loads((directory / "ppo.json").read_text())
            tensors = torch.load(directory / "ppo.pt", weights_only=True)
        except FileNotFoundError as exc:
            raise ValueError(f"{directory}: no PPO state ({exc.filename} not found)") from exc
        if manifest.get("format") != FORMAT_VERSION:
            raise ValueError(f"{directory}: unknown PPO state format {manifest.get('format')!r}")
        config = PPOConfig.from_mapping(manifest["config"])
        check_restored_config(self.agent.config, config, fixed=SHAPE_FIELDS, where=directory)
        agent = PPOAgent(*self.spaces, config)
        agent.net.load_state_dict(tensors["net"])
        agent.optimizer.load_state_dict(tensors["optimizer"])
        agent.generator.set_state(tensors["generator"])
        if tensors["anchor"]:
            weights = {k: v.numpy() for k, v in tensors["anchor"].items()}
            agent.set_proximal_anchor(weights, manifest["proximal_mu"])
        agent.rng.bit_generator.state = manifest["rng"]
        if agent.reward_scale is not None and manifest["reward_scale"] is not None:
            agent.reward_scale.load(manifest["reward_scale"])
        agent.steps, agent.episodes = manifest["steps"], manifest["episodes"]
        agent.updates, agent.last_update = manifest["updates"], manifest["last_update"]
        self.agent = agent
