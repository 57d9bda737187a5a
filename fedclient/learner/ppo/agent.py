"""The PPO agent: acting, the rollout, the clipped-objective update and federated weights.

The whole algorithm (Schulman et al. 2017), per environment step (``observe``)::

    store (s, a, log pi(a|s), V(s), r) in the rollout; r += gamma * V(s') on a truncation
    every rollout_steps steps (and at the end of every train call):
        advantages = GAE(gamma, lambda); returns = advantages + V
        for each of `epochs` passes, for each shuffled minibatch:
            ratio = pi(a|s) / pi_old(a|s)
            loss = -mean(min(ratio * A, clip(ratio, 1 - e, 1 + e) * A))
                   + value_coef * mean((V(s) - returns)^2) / 2 - entropy_coef * H
                   + mu / 2 * ||w - w_anchor||^2        (only while a FedProx anchor is set)

Discrete actions are drawn from a softmax over logits. Box actions are drawn from a Gaussian in
[-1, 1] units (a state-independent learnt standard deviation), then clipped to [-1, 1] and
rescaled to the action box; the log-probability is that of the unclipped draw (as CleanRL and
Stable-Baselines3 do). Greedy evaluation takes the most likely action: the argmax, or the mean.

Federation exchanges every parameter (both networks, ``log_std``, the observation statistics)
as named float32 numpy arrays; a round's update is their change, as for the DDQN.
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

from fedclient.learner.base import Weights, checked_weights
from fedclient.learner.episodes import Transition
from fedclient.learner.ppo.config import PPOConfig
from fedclient.learner.ppo.network import ActorCritic
from fedclient.learner.ppo.rollout import FloatArray, Rollout, RolloutBatch

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class ActionMap:
    """Between the policy's action units and the environment's action space."""

    def __init__(self, space: gym.Space[Any]) -> None:
        self.shape: tuple[int, ...]
        if isinstance(space, spaces.Discrete):
            if space.start != 0:
                raise ValueError(f"a Discrete action space must start at 0, got {space}")
            self.continuous, self.dim, self.shape = False, int(space.n), ()
            self.low = self.high = np.zeros(0, dtype=np.float32)
        elif isinstance(space, spaces.Box) and len(space.shape) == 1:
            self.continuous, self.dim, self.shape = True, int(space.shape[0]), space.shape
            self.low = space.low.astype(np.float32)
            self.high = space.high.astype(np.float32)
        else:
            raise ValueError(f"action space must be Discrete(n) or a 1-D Box, got {space}")
        self.bounded = bool(np.isfinite(self.low).all() and np.isfinite(self.high).all())

    def to_env(self, raw: npt.NDArray[np.float32]) -> Any:
        """The environment action for a policy output (an index, or a point in [-1, 1])."""
        if not self.continuous:
            return int(raw)
        if not self.bounded:
            return np.clip(raw, self.low, self.high).astype(np.float32)
        unit = np.clip(raw, -1.0, 1.0)
        return (self.low + (unit + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)


class RewardScale:
    """Divides rewards by a running standard deviation of the discounted return."""

    def __init__(self, gamma: float) -> None:
        self.gamma = gamma
        self.ret = 0.0
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def __call__(self, reward: float, episode_ended: bool) -> float:
        self.ret = self.ret * self.gamma + reward
        self.count += 1
        delta = self.ret - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (self.ret - self.mean)
        if episode_ended:
            self.ret = 0.0
        var = self.m2 / self.count if self.count > 1 else 1.0
        return reward / math.sqrt(var + 1e-8)

    def state(self) -> dict[str, float]:
        return {"ret": self.ret, "count": self.count, "mean": self.mean, "m2": self.m2}

    def load(self, state: Mapping[str, float]) -> None:
        self.ret, self.mean, self.m2 = state["ret"], state["mean"], state["m2"]
        self.count = int(state["count"])


class PPOAgent:
    """A PPO learner for a Box observation space and a Discrete or 1-D Box action space.

    Public state (read by the checkpoint and the learner): ``net``, ``optimizer``,
    ``generator`` (action sampling), ``rng`` (minibatch shuffling), ``rollout``, the counters
    ``steps``, ``episodes`` and ``updates``, and ``last_update`` (the figures of the latest
    update: losses, entropy, approximate KL, clip fraction, explained variance).
    """

    def __init__(
        self,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        config: PPOConfig | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"observation space must be Box, got {observation_space}")
        self.config = config = config if config is not None else PPOConfig()
        self.obs_dim = math.prod(observation_space.shape)
        self.actions = ActionMap(action_space)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.net = ActorCritic(
                self.obs_dim,
                self.actions.dim,
                continuous=self.actions.continuous,
                hidden_sizes=config.hidden_sizes,
                activation=config.activation,
                normalize=config.normalize_observations,
                observation_clip=config.observation_clip,
                log_std_init=config.log_std_init,
            )
        self.optimizer = torch.optim.Adam(
            self.trainable(), lr=config.learning_rate, eps=1e-5, fused=True
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.rollout = Rollout(config.rollout_steps, self.obs_dim, self.actions.shape)
        self.reward_scale = RewardScale(config.gamma) if config.normalize_rewards else None
        self.steps = self.episodes = self.updates = 0
        self.last_update: dict[str, float] = {}
        self._anchor: list[torch.Tensor] | None = None
        self._mu = 0.0
        self._pending: tuple[FloatArray, FloatArray, FloatArray, float, float] | None = None
        self._episode_sums = [0.0, 0.0, 0]  # value, entropy, steps

    def trainable(self) -> list[nn.Parameter]:
        """The parameters the optimiser changes (not the observation statistics)."""
        return [p for p in self.net.parameters() if p.requires_grad]

    # -- acting ---------------------------------------------------------------------------------
    def _obs(self, obs: npt.ArrayLike) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))

    @torch.no_grad()
    def act(self, obs: npt.ArrayLike) -> Any:
        """Draw an action for one observation while training (the hot path: no
        ``torch.distributions`` objects, one forward pass of each network)."""
        x = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        features = self.net.features(torch.from_numpy(x))
        head = self.net.policy(features)[0]
        value = float(self.net.state_value(features))
        if self.net.log_std is None:
            log_probs = torch.log_softmax(head, dim=-1)
            raw = torch.multinomial(log_probs.exp(), 1, generator=self.generator)
            log_prob = float(log_probs[raw])
            entropy = float(-(log_probs.exp() * log_probs).sum())
        else:
            log_std = self.net.log_std
            noise = torch.randn(head.shape, generator=self.generator)
            raw = head + log_std.exp() * noise
            log_prob = float((-0.5 * noise**2 - log_std - _HALF_LOG_2PI).sum())
            entropy = float((0.5 + _HALF_LOG_2PI + log_std).sum())
        sums = self._episode_sums
        sums[0], sums[1], sums[2] = sums[0] + value, sums[1] + entropy, int(sums[2]) + 1
        action = raw.numpy().astype(np.float32).reshape(self.actions.shape)
        self._pending = (x[0], features[0].numpy(), action, log_prob, value)
        return self.actions.to_env(action)

    @torch.no_grad()
    def act_greedy(self, obs: npt.ArrayLike) -> Any:
        """The most likely action (argmax, or the Gaussian's mean); changes nothing."""
        head = self.net.policy(self.net.features(self._obs(obs)))[0]
        raw = head.argmax() if not self.actions.continuous else head
        return self.actions.to_env(raw.numpy().astype(np.float32))

    @torch.no_grad()
    def outputs(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """For a batch of observations: the policy head (logits or the Gaussian's mean) and
        V, side by side, shape (n, action_dim + 1)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim))
        features = self.net.features(x)
        values = self.net.state_value(features).unsqueeze(-1)
        return torch.cat([self.net.policy(features), values], dim=-1).numpy()

    @torch.no_grad()
    def value(self, obs: npt.ArrayLike) -> float:
        """V(obs) with the current normalisation (not updated)."""
        return float(self.net.state_value(self.net.features(self._obs(obs))))

    # -- learning -------------------------------------------------------------------------------
    def observe(self, t: Transition) -> None:
        """Store the step ``act`` chose; learn when the rollout is full."""
        if self._pending is None:
            raise RuntimeError("observe() needs the act() of the same step first")
        raw_obs, features, action, log_prob, value = self._pending
        self._pending = None
        ended = t.terminated or t.truncated
        reward = t.reward
        if self.reward_scale is not None:
            reward = self.reward_scale(reward, ended)
        if t.truncated and not t.terminated:  # a time limit: the future still counts
            reward += self.config.gamma * self.value(t.next_obs)
        self.rollout.add(raw_obs, features, action, log_prob, value, reward, ended)
        self.steps += 1
        if self.rollout.full:
            self.learn(0.0 if ended else self.value(t.next_obs))

    def end_episode(self) -> dict[str, float]:
        """Count a finished episode; its figures (mean V and policy entropy over its steps,
        and the latest update's)."""
        self.episodes += 1
        value, entropy, steps = self._episode_sums
        self._episode_sums = [0.0, 0.0, 0]
        steps = max(int(steps), 1)
        return {"value": value / steps, "entropy": entropy / steps, **self.last_update}

    def learn(self, last_value: float = 0.0) -> None:
        """Update on the rollout collected so far (if any) and empty it."""
        if self.rollout.size == 0:
            return
        batch = self.rollout.batch(last_value, self.config.gamma, self.config.gae_lambda)
        raw_obs = torch.from_numpy(self.rollout.raw_obs[: self.rollout.size].copy())
        self.rollout.clear()
        self.update(batch)
        if self.net.obs_norm is not None:  # the next rollout is normalised with these steps too
            self.net.obs_norm.update(raw_obs)

    def discard_rollout(self) -> None:
        """Forget steps collected by another policy (before new weights, or after an
        interrupted train call)."""
        self.rollout.clear()
        self._pending = None
        self._episode_sums = [0.0, 0.0, 0]

    def update(self, batch: RolloutBatch) -> None:
        """``epochs`` passes of minibatch Adam steps on ``batch`` (see the module docstring)."""
        cfg = self.config
        data = [torch.from_numpy(a) for a in batch]
        n = len(batch.obs)
        figures: list[dict[str, float]] = []
        for _ in range(cfg.epochs):
            order = self.rng.permutation(n)
            for start in range(0, n, cfg.minibatch_size):
                index = torch.from_numpy(order[start : start + cfg.minibatch_size])
                figures.append(self._step(*(d[index] for d in data)))
            if cfg.target_kl is not None and figures[-1]["approx_kl"] > cfg.target_kl:
                break
        self.updates += 1
        last = {k: float(np.mean([f[k] for f in figures])) for k in figures[0]}
        last["explained_variance"] = _explained_variance(batch.values, batch.returns)
        self.last_update = last

    def _step(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        old_log_probs: torch.Tensor,
        old_values: torch.Tensor,
        advantages: torch.Tensor,
        returns: torch.Tensor,
    ) -> dict[str, float]:
        cfg = self.config
        dist = self.net.distribution(obs)
        log_ratio = _log_prob(dist, actions) - old_log_probs
        ratio = log_ratio.exp()
        if cfg.normalize_advantages and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        clipped = ratio.clamp(1.0 - cfg.clip_range, 1.0 + cfg.clip_range)
        policy_loss = -torch.min(ratio * advantages, clipped * advantages).mean()
        values = self.net.state_value(obs)
        value_loss = 0.5 * (values - returns).pow(2)
        if cfg.value_clip_range is not None:
            delta = (values - old_values).clamp(-cfg.value_clip_range, cfg.value_clip_range)
            value_loss = torch.max(value_loss, 0.5 * (old_values + delta - returns).pow(2))
        entropy = _entropy(dist).mean()
        loss = policy_loss + cfg.value_coef * value_loss.mean() - cfg.entropy_coef * entropy
        loss = loss + self._proximal_term()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.trainable(), cfg.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_fraction = ((ratio - 1.0).abs() > cfg.clip_range).float().mean()
        return {
            "loss": float(loss.detach()),
            "policy_loss": float(policy_loss.detach()),
            "value_loss": float(value_loss.detach().mean()),
            "entropy_loss": -float(entropy.detach()),
            "approx_kl": float(approx_kl),
            "clip_fraction": float(clip_fraction),
        }

    def _proximal_term(self) -> torch.Tensor:
        if self._anchor is None or self._mu <= 0.0:
            return torch.zeros(())
        distance = sum(
            (torch.sum((p - a) ** 2) for p, a in zip(self.trainable(), self._anchor, strict=True)),
            start=torch.zeros(()),
        )
        return 0.5 * self._mu * distance

    # -- federated weights ------------------------------------------------------------------------
    def get_weights(self) -> Weights:
        """Every parameter: name -> float32 array (a copy), in a fixed order."""
        return {name: p.detach().numpy().copy() for name, p in self.net.named_parameters()}

    def set_weights(self, weights: Mapping[str, npt.ArrayLike]) -> None:
        """Adopt federated weights (the optimiser's moments are kept). ``ValueError`` on
        missing or extra names, wrong shapes or non-finite values, changing nothing."""
        tensors = self._checked(weights, dict(self.net.named_parameters()))
        with torch.no_grad():
            for p, value in zip(self.net.parameters(), tensors, strict=True):
                p.copy_(value)
        self.discard_rollout()

    def set_proximal_anchor(self, weights: Mapping[str, npt.ArrayLike] | None, mu: float) -> None:
        """FedProx: add ``mu / 2 * ||w - weights||^2`` to the loss until cleared with None."""
        if weights is None:
            self._anchor, self._mu = None, 0.0
            return
        if isinstance(mu, bool) or not isinstance(mu, int | float) or not mu >= 0 or mu == math.inf:
            raise ValueError(f"mu must be a finite number >= 0, got {mu!r}")
        trainable = {n: p for n, p in self.net.named_parameters() if p.requires_grad}
        self._anchor = self._checked({n: weights[n] for n in trainable if n in weights}, trainable)
        self._mu = float(mu)

    @property
    def proximal_anchor(self) -> tuple[Weights | None, float]:
        """The FedProx anchor (named arrays of the trainable parameters, or None) and ``mu``."""
        if self._anchor is None:
            return None, 0.0
        names = [n for n, p in self.net.named_parameters() if p.requires_grad]
        return {n: a.numpy().copy() for n, a in zip(names, self._anchor, strict=True)}, self._mu

    @staticmethod
    def _checked(
        weights: Mapping[str, npt.ArrayLike], params: Mapping[str, nn.Parameter]
    ) -> list[torch.Tensor]:
        shapes = {name: tuple(p.shape) for name, p in params.items()}
        return [torch.from_numpy(a) for a in checked_weights(weights, shapes)]


def _log_prob(dist: torch.distributions.Distribution, actions: torch.Tensor) -> torch.Tensor:
    log_prob: torch.Tensor = dist.log_prob(actions)
    return log_prob.sum(-1) if isinstance(dist, torch.distributions.Normal) else log_prob


def _entropy(dist: torch.distributions.Distribution) -> torch.Tensor:
    entropy: torch.Tensor = dist.entropy()
    return entropy.sum(-1) if isinstance(dist, torch.distributions.Normal) else entropy


def _explained_variance(values: npt.NDArray[np.float32], returns: npt.NDArray[np.float32]) -> float:
    """1 - Var(returns - values) / Var(returns): how much of the return V explains (1 is
    perfect, 0 no better than a constant; 0 when the returns do not vary)."""
    var = float(np.var(returns))
    return 0.0 if var == 0.0 else 1.0 - float(np.var(returns - values)) / var
