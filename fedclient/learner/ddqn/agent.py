"""The Double-DQN agent: acting, storing experience, the update rule and federated weights.

The whole algorithm, per environment step (``observe``)::

    store (s, a, r, s', terminated) in the replay buffer
    every learn_every steps after burn_in: sample a batch and take one gradient step on
        loss = L(Q(s, a), r + gamma * (1 - terminated) * Q_target(s', argmax_a' Q(s', a')))
             + mu / 2 * ||w - w_anchor||^2        (only while a FedProx anchor is set)
    every target_sync_every steps: target <- tau * online + (1 - tau) * target

``terminated`` is the MDP's end (goal, crash); a time-limit truncation is not stored as terminal,
so the bootstrap continues through it. With ``double_dqn=False`` the target is the plain DQN
``max_a' Q_target(s', a')``.

Federation exchanges the *online* network's parameters as named float32 numpy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from fedclient.learner.base import Weights, checked_weights
from fedclient.learner.ddqn.config import DQNConfig, epsilon_at
from fedclient.learner.ddqn.network import QNetwork
from fedclient.learner.ddqn.replay import ReplayBatch, ReplayBuffer


class DQNAgent:
    """A Double-DQN learner for any flat-or-not Box observation and Discrete action space.

    Public state (read by the checkpoint and the training loop; change it only through methods):
    ``online`` and ``target`` networks, ``optimizer`` (Adam), ``replay`` buffer, ``rng`` (the
    agent's only source of randomness after initialisation: exploration and sampling), and the
    counters ``steps`` (transitions observed), ``episodes`` (episodes ended) and ``updates``
    (gradient steps taken).
    """

    def __init__(
        self, obs_shape: tuple[int, ...], n_actions: int, config: DQNConfig | None = None
    ) -> None:
        self.config = config if config is not None else DQNConfig()
        self.obs_shape = tuple(int(n) for n in obs_shape)
        self.n_actions = int(n_actions)
        obs_dim = math.prod(self.obs_shape)
        # Seed the initialisation without touching the caller's global torch RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed)
            self.online = QNetwork(obs_dim, self.n_actions, self.config.hidden_sizes)
            self.target = QNetwork(obs_dim, self.n_actions, self.config.hidden_sizes)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(
            self.online.parameters(), lr=self.config.learning_rate, fused=True
        )
        self.replay = ReplayBuffer(self.config.buffer_size, self.obs_shape)
        self.rng = np.random.default_rng(self.config.seed)
        self.steps = 0
        self.episodes = 0
        self.updates = 0
        self._anchor: list[torch.Tensor] | None = None
        self._mu = 0.0
        self._last_loss: torch.Tensor | None = None
        self._q: torch.Tensor | None = None
        self._sums: list[torch.Tensor] = []  # this episode's losses and mean Q values

    @classmethod
    def for_env(cls, env: gym.Env[Any, Any], config: DQNConfig | None = None) -> DQNAgent:
        """An agent sized for a Gymnasium env with a Box observation and Discrete action space."""
        return cls.for_spaces(env.observation_space, env.action_space, config)

    @classmethod
    def for_spaces(
        cls,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        config: DQNConfig | None = None,
    ) -> DQNAgent:
        """An agent for a Box observation space and a Discrete action space (from 0)."""
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"observation space must be Box, got {observation_space}")
        if not isinstance(action_space, spaces.Discrete) or action_space.start != 0:
            raise ValueError(f"action space must be Discrete(n) from 0, got {action_space}")
        return cls(observation_space.shape, int(action_space.n), config)

    @property
    def epsilon(self) -> float:
        """The current exploration rate (a function of the step and episode counters)."""
        return epsilon_at(self.config, steps=self.steps, episodes=self.episodes)

    @property
    def last_loss(self) -> float | None:
        """Loss of the most recent gradient step (None before the first)."""
        return None if self._last_loss is None else float(self._last_loss)

    def act(self, obs: npt.ArrayLike, *, greedy: bool = False) -> int:
        """Epsilon-greedy action for one observation; ``greedy=True`` never explores."""
        if not greedy and self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.n_actions))
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(1, -1))
        with torch.inference_mode():
            return int(self.online(x).argmax())

    def observe(
        self,
        obs: npt.ArrayLike,
        action: int,
        reward: float,
        next_obs: npt.ArrayLike,
        terminated: bool,
    ) -> None:
        """Record one environment step and learn / sync the target when they are due.

        Pass Gymnasium's ``terminated``, never ``truncated`` (see the module docstring).
        """
        self.replay.add(obs, action, reward, next_obs, terminated)
        self.steps += 1
        config = self.config
        if self.steps >= config.burn_in and self.steps % config.learn_every == 0:
            self._last_loss = self.update(self.replay.sample(config.batch_size, self.rng))
        if self.steps % config.target_sync_every == 0:
            self.sync_target()

    def end_episode(self) -> None:
        """Count a finished episode (this is what advances the per-episode epsilon schedule)."""
        self.episodes += 1

    def td_target(self, batch: ReplayBatch) -> torch.Tensor:
        """``r + gamma * (1 - terminated) * V(s')``, with V from the (Double-)DQN rule."""
        rewards, next_obs, terminated = _tensors(batch.rewards, batch.next_obs, batch.terminated)
        next_obs = next_obs.reshape(len(next_obs), -1)
        with torch.no_grad():
            next_q = self.target(next_obs)
            next_value: torch.Tensor
            if self.config.double_dqn:
                next_actions = self.online(next_obs).argmax(dim=1, keepdim=True)
                next_value = next_q.gather(1, next_actions).squeeze(1)
            else:
                next_value = next_q.max(dim=1).values
            return rewards + self.config.gamma * (1.0 - terminated) * next_value

    def loss(self, batch: ReplayBatch) -> torch.Tensor:
        """The differentiable training loss on ``batch``, FedProx term included while set."""
        obs, actions = _tensors(batch.obs, batch.actions)
        q = self.online(obs.reshape(len(obs), -1)).gather(1, actions.unsqueeze(1)).squeeze(1)
        self._q = q.detach().mean()
        target = self.td_target(batch)
        loss_fn = F.smooth_l1_loss if self.config.loss == "huber" else F.mse_loss
        loss = loss_fn(q, target)
        if self._anchor is not None and self._mu > 0.0:
            params = self.online.parameters()
            distance = sum(
                (torch.sum((p - a) ** 2) for p, a in zip(params, self._anchor, strict=True)),
                start=torch.zeros(()),
            )
            loss = loss + 0.5 * self._mu * distance
        return loss

    def update(self, batch: ReplayBatch) -> torch.Tensor:
        """One Adam step on ``batch``; returns the (detached) loss before the step."""
        loss = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        if self.config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.online.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        self.updates += 1
        detached = loss.detach()
        if self._q is not None:
            self._sums.append(torch.stack((detached, self._q)))
        return detached

    def episode_figures(self) -> dict[str, float]:
        """The mean loss and mean Q(s, a) of the gradient steps since the last call (empty if
        none), for the episode's record; starts the next episode's sums."""
        sums, self._sums = self._sums, []
        if not sums:
            return {}
        loss, q = torch.stack(sums).mean(dim=0).tolist()
        return {"loss": loss, "q": q}

    def sync_target(self, tau: float | None = None) -> None:
        """``target <- tau * online + (1 - tau) * target`` (default: the config's ``tau``)."""
        tau = self.config.tau if tau is None else tau
        with torch.no_grad():
            for t, o in zip(self.target.parameters(), self.online.parameters(), strict=True):
                if tau == 1.0:
                    t.copy_(o)
                else:
                    t.lerp_(o, tau)

    def q_values(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """The online network's Q-values for a batch of observations, shape (n, n_actions)."""
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(-1, *self.obs_shape))
        with torch.inference_mode():
            q = self.online(x.reshape(x.shape[0], -1)).numpy()
        return np.array(q, dtype=np.float32)

    def get_weights(self) -> Weights:
        """The online network's parameters: name -> float32 array (a copy), in a fixed order."""
        return {name: p.detach().numpy().copy() for name, p in self.online.named_parameters()}

    def set_weights(
        self, weights: Mapping[str, npt.ArrayLike], *, sync_target: bool | None = None
    ) -> None:
        """Load federated weights into the online network.

        ``sync_target`` (default: the config's ``target_follows_global``) also hard-copies them
        into the target network. The optimiser's moment estimates are kept. Raises
        ``ValueError`` on missing or extra names, wrong shapes or non-finite values, leaving
        the agent unchanged.
        """
        tensors = self._checked_tensors(weights)
        with torch.no_grad():
            for p, value in zip(self.online.parameters(), tensors, strict=True):
                p.copy_(value)
        follow = self.config.target_follows_global if sync_target is None else sync_target
        if follow:
            self.sync_target(tau=1.0)

    def set_proximal_anchor(
        self, weights: Mapping[str, npt.ArrayLike] | None, mu: float = 0.0
    ) -> None:
        """FedProx: add ``mu / 2 * ||w - weights||^2`` to the loss until cleared with None."""
        if weights is None:
            self._anchor, self._mu = None, 0.0
            return
        if (
            isinstance(mu, bool)
            or not isinstance(mu, int | float)
            or not math.isfinite(mu)
            or mu < 0
        ):
            raise ValueError(f"mu must be a finite number >= 0, got {mu!r}")
        self._anchor, self._mu = self._checked_tensors(weights), float(mu)

    @property
    def proximal_anchor(self) -> tuple[Weights | None, float]:
        """The FedProx anchor (as named arrays, or None) and its ``mu``."""
        if self._anchor is None:
            return None, 0.0
        names = [name for name, _ in self.online.named_parameters()]
        return {n: a.numpy().copy() for n, a in zip(names, self._anchor, strict=True)}, self._mu

    def _checked_tensors(self, weights: Mapping[str, npt.ArrayLike]) -> list[torch.Tensor]:
        shapes = {name: tuple(p.shape) for name, p in self.online.named_parameters()}
        return [torch.from_numpy(a) for a in checked_weights(weights, shapes)]


def _tensors(*arrays: np.ndarray) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(a) for a in arrays)
