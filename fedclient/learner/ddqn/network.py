"""The Q-network: a plain MLP from a flat observation to one value per action."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import nn


class QNetwork(nn.Sequential):
    """``obs_dim -> hidden_sizes... -> n_actions``, a ReLU after every hidden layer.

    Layers are named ``hidden1`` ... ``hiddenN`` and ``output``, so the parameter names (and
    the federated weight names built from them) read ``hidden1.weight``, ``hidden1.bias``, ...,
    ``output.bias``, in that order, whatever the sizes.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden_sizes: Sequence[int]) -> None:
        if obs_dim < 1 or n_actions < 1:
            raise ValueError(f"obs_dim and n_actions must be >= 1, got {obs_dim}, {n_actions}")
        layers: OrderedDict[str, nn.Module] = OrderedDict()
        width = obs_dim
        for index, size in enumerate(hidden_sizes, start=1):
            layers[f"hidden{index}"] = nn.Linear(width, size)
            layers[f"relu{index}"] = nn.ReLU()
            width = size
        layers["output"] = nn.Linear(width, n_actions)
        super().__init__(layers)
        self.obs_dim = obs_dim
        self.n_actions = n_actions


class GreedyQPolicy(nn.Module):
    """``obs (B, obs_dim) -> (argmax_a Q (B,) int64, Q (B, n_actions))``: what
    ``fedclient export`` writes to a policy file."""

    def __init__(self, q: QNetwork) -> None:
        super().__init__()
        self.q = q

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        values: torch.Tensor = self.q(obs)
        return values.argmax(dim=-1), values
