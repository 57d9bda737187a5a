"""PPO configuration: one frozen dataclass, validated, with a docstring per field.

The defaults are CleanRL's and Stable-Baselines3's for classic-control tasks, with a rollout
of 1,024 steps (a few episodes of the navigation task) so that a federation round of 200
episodes holds a dozen or more updates. ``fedclient/presets.toml`` holds the per-environment
settings ``fedclient train --env ID`` starts from.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from fedrl.options import build_options, check_field_types, require, require_positive

Activation = Literal["tanh", "relu"]


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """Everything that shapes a PPO learner (``[learner] type = "ppo"``)."""

    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers of the policy and of the value network (two separate MLPs,
    as CleanRL and Stable-Baselines3 use for PPO)."""

    activation: Activation = "tanh"
    """Hidden-layer nonlinearity: ``tanh`` (the PPO paper's) or ``relu``."""

    learning_rate: float = 3e-4
    """Adam step size of both networks."""

    rollout_steps: int = 1024
    """Environment steps collected with the current policy before each update (the on-policy
    rollout). Whatever a ``train`` call collected after its last full rollout is learnt from at
    its end, so a federation round's update holds all of its episodes."""

    epochs: int = 10
    """Passes over each rollout."""

    minibatch_size: int = 64
    """Transitions per gradient step."""

    gamma: float = 0.99
    """Discount factor in [0, 1]."""

    gae_lambda: float = 0.95
    """GAE's lambda in [0, 1]: 0 is the one-step TD advantage, 1 the Monte-Carlo return."""

    clip_range: float = 0.2
    """The clipped objective's epsilon: the probability ratio is clipped to [1 - e, 1 + e]."""

    value_clip_range: float | None = None
    """Clip the value update around the rollout's values by this much (None: no clipping,
    which Andrychowicz et al. 2021 found as good or better)."""

    value_coef: float = 0.5
    """Weight of the value loss in the total loss."""

    entropy_coef: float = 0.0
    """Weight of the entropy bonus (exploration); 0.01 helps on some discrete tasks."""

    max_grad_norm: float | None = 0.5
    """Clip the gradient's global L2 norm to this (None: no clipping)."""

    normalize_advantages: bool = True
    """Standardise the advantages of each minibatch."""

    target_kl: float | None = None
    """Stop a rollout's epochs early once the approximate KL divergence from the rollout's
    policy exceeds this (None: always run every epoch)."""

    normalize_observations: bool = True
    """Standardise observations with a running mean and variance (updated with each rollout
    after learning from it, frozen while evaluating). They are part of the federated weights
    (``obs_norm.mean``, ``obs_norm.var``), so the global model carries the normalisation its
    network expects, and exported policies apply it inside the file."""

    observation_clip: float = 10.0
    """Clip standardised observations to +-this."""

    normalize_rewards: bool = False
    """Scale rewards by a running estimate of the discounted return's standard deviation (for
    tasks whose rewards are large, such as Pendulum's). The scale is this robot's own."""

    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy (Box actions), a state-independent
    learnt parameter. Actions are drawn in [-1, 1] units, rescaled to the action box and
    clipped to it (the navigation task's box is within the bridge's velocity limits)."""

    seed: int = 0
    """Seed of the network initialisation, action sampling and minibatch shuffling."""

    def __post_init__(self) -> None:
        check_field_types(self)
        positive = bool(self.hidden_sizes) and all(n >= 1 for n in self.hidden_sizes)
        require(positive, "hidden_sizes", "must be positive integers", self.hidden_sizes)
        require(self.activation in ("tanh", "relu"), "activation", "must be tanh or relu",
                self.activation)  # fmt: skip
        require_positive("learning_rate", self.learning_rate)
        for name in ("rollout_steps", "epochs", "minibatch_size"):
            require(getattr(self, name) >= 1, name, "must be >= 1", getattr(self, name))
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            require(0.0 <= value <= 1.0, name, "must be in [0, 1]", value)
        require_positive("clip_range", self.clip_range)
        for name in ("value_clip_range", "max_grad_norm", "target_kl"):
            if getattr(self, name) is not None:
                require_positive(name, getattr(self, name))
        for name in ("value_coef", "entropy_coef"):
            value = getattr(self, name)
            require(value >= 0.0, name, "must be >= 0", value)
        require_positive("observation_clip", self.observation_clip)
        require(-20.0 <= self.log_std_init <= 2.0, "log_std_init", "must be in [-20, 2]",
                self.log_std_init)  # fmt: skip
        require(self.seed >= 0, "seed", "must be >= 0", self.seed)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PPOConfig:
        """Build a config from plain data (a TOML table, JSON); unknown keys are an error."""
        return build_options(cls, values, owner="PPOConfig")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data that ``from_mapping`` turns back into an equal config."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["hidden_sizes"] = list(self.hidden_sizes)
        return data
