"""PPO's networks: a policy MLP and a value MLP, and the running observation normaliser.

Parameter names (and so the federated weight names) read ``policy.hidden1.weight``, ...,
``policy.output.bias``, ``value.hidden1.weight``, ..., ``value.output.bias``, then
``log_std`` for a Gaussian policy and ``obs_norm.mean`` / ``obs_norm.var`` when observations
are normalised. Initialisation is orthogonal (gain sqrt 2 in the hidden layers, 0.01 for the
policy output, 1 for the value output), as in the PPO implementations that work (Huang et al.
2022, "The 37 implementation details of PPO").
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import nn

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}
MIN_VARIANCE = 1e-8
"""Floor of the normaliser's variance wherever it is used (a federated or damaged variance of
zero or below can never divide by zero)."""


def mlp(
    inputs: int, outputs: int, hidden: Sequence[int], activation: str, gain: float
) -> nn.Module:
    """``inputs -> hidden... -> outputs``, named ``hidden1``... ``output``, orthogonally
    initialised (``gain`` for the output layer)."""
    layers: OrderedDict[str, nn.Module] = OrderedDict()
    width = inputs
    for index, size in enumerate(hidden, start=1):
        layer = nn.Linear(width, size)
        nn.init.orthogonal_(layer.weight, math.sqrt(2.0))
        nn.init.zeros_(layer.bias)
        layers[f"hidden{index}"] = layer
        layers[f"act{index}"] = _ACTIVATIONS[activation]()
        width = size
    output = nn.Linear(width, outputs)
    nn.init.orthogonal_(output.weight, gain)
    nn.init.zeros_(output.bias)
    layers["output"] = output
    return nn.Sequential(layers)


class ObservationNormalizer(nn.Module):
    """``clip((x - mean) / sqrt(var + 1e-8), -clip, clip)`` with a running mean and variance.

    ``mean`` and ``var`` are parameters without gradient, so they travel with the federated
    weights; ``count`` (how many observations this robot's estimate rests on) is a buffer,
    this robot's own. :meth:`update` merges a batch (Chan et al.'s parallel algorithm); the
    agent calls it with each rollout's observations after learning from them, so a rollout is
    normalised with one set of statistics throughout.
    """

    count: torch.Tensor

    def __init__(self, size: int, clip: float) -> None:
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(size), requires_grad=False)
        self.var = nn.Parameter(torch.ones(size), requires_grad=False)
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = torch.rsqrt(self.var.clamp(min=MIN_VARIANCE) + 1e-8)
        return torch.clamp((x - self.mean) * scale, -self.clip, self.clip)

    @torch.no_grad()
    def update(self, batch: torch.Tensor) -> None:
        """Merge the statistics of ``batch`` (shape (N, size)) into the running estimate."""
        count = self.count.item()
        n = batch.shape[0]
        batch_mean = batch.mean(dim=0)
        batch_var = batch.var(dim=0, unbiased=False)
        delta = batch_mean - self.mean
        total = count + n
        self.mean.add_(delta * (n / total))
        m2 = self.var * count + batch_var * n + delta**2 * (count * n / total)
        self.var.copy_(m2 / total)
        self.count.fill_(total)


class ActorCritic(nn.Module):
    """The policy (logits, or the mean of a Gaussian in [-1, 1] action units) and the value.

    ``continuous`` picks the Gaussian head: ``log_std`` is a learnt state-independent vector.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        continuous: bool,
        hidden_sizes: Sequence[int],
        activation: str = "tanh",
        normalize: bool = True,
        observation_clip: float = 10.0,
        log_std_init: float = 0.0,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}")
        self.obs_dim, self.action_dim, self.continuous = obs_dim, action_dim, continuous
        self.policy = mlp(obs_dim, action_dim, hidden_sizes, activation, gain=0.01)
        self.value = mlp(obs_dim, 1, hidden_sizes, activation, gain=1.0)
        self.log_std: nn.Parameter | None = None
        if continuous:
            self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))
        self.obs_norm = ObservationNormalizer(obs_dim, observation_clip) if normalize else None

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The networks' input: ``obs`` (B, obs_dim), normalised if configured."""
        return self.obs_norm(obs) if self.obs_norm is not None else obs

    def distribution(self, x: torch.Tensor) -> torch.distributions.Distribution:
        """The action distribution at normalised observations ``x``."""
        head = self.policy(x)
        if self.log_std is None:
            return torch.distributions.Categorical(logits=head, validate_args=False)
        std = self.log_std.exp().expand_as(head)
        return torch.distributions.Normal(head, std, validate_args=False)

    def state_value(self, x: torch.Tensor) -> torch.Tensor:
        """V at normalised observations ``x``, shape (B,)."""
        out: torch.Tensor = self.value(x).squeeze(-1)
        return out
