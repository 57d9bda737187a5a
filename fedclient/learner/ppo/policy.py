"""PPO's greedy policy as one torch module: what ``fedclient export`` writes to a file."""

from __future__ import annotations

import torch
from torch import nn

from fedclient.learner.ppo.agent import ActionMap
from fedclient.learner.ppo.network import ActorCritic


class GreedyPolicy(nn.Module):
    """``obs (B, obs_dim) float32 -> (action, head)``, the observation normalisation inside.

    ``action`` is the argmax (int64, (B,)) of the logits, or the Gaussian's mean clipped to
    [-1, 1] and rescaled to the action box (float32, (B, A)): what the environment takes.
    ``head`` is the policy network's raw output (the logits, or the mean in [-1, 1] units).
    """

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, net: ActorCritic, actions: ActionMap) -> None:
        super().__init__()
        self.net = net
        self.continuous = actions.continuous
        self.bounded = actions.bounded
        self.register_buffer("low", torch.from_numpy(actions.low.copy()))
        self.register_buffer("high", torch.from_numpy(actions.high.copy()))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        head: torch.Tensor = self.net.policy(self.net.features(obs))
        if not self.continuous:
            return head.argmax(dim=-1), head
        low, high = self.low, self.high
        if not self.bounded:
            return torch.maximum(torch.minimum(head, high), low), head
        unit = head.clamp(-1.0, 1.0)
        return low + (unit + 1.0) * 0.5 * (high - low), head
