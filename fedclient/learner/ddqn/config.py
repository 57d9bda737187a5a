"""Learner configuration: one frozen dataclass, its validation, the paper's preset and epsilon.

The defaults are chosen so that a run of the paper's size (800 episodes of at most 200 steps,
i.e. at most 160,000 environment steps) learns the navigation task with that task's default
reward (``NavigationConfig``: a +10 goal; measured in docs/RESULTS.md, 93% greedy success for
one robot). With the paper's +1 goal no gamma of 0.9 or more learns to reach the target: see
``gamma``. Where the defaults differ from the paper's public code (available as
``DQNConfig.paper()``) the field docstring says so and why. The short version: that code waits
10,000 steps before its first update, syncs the target network every 10,000 steps and decays
epsilon by x0.9992 per episode, so after 800 episodes a robot still explores about half of the
time (0.9992**800 = 0.53) and its target network has been refreshed at most 16 times. Our
defaults start learning after 1,000 steps, refresh the target every 1,000 steps and reach the
exploration floor after roughly 600 episodes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from fedrl.options import build_options, check_field_types, require, require_positive

EpsilonSchedule = Literal["episode", "linear"]
LossName = Literal["mse", "huber"]

PAPER_HIDDEN_SIZES: tuple[int, ...] = (128, 128, 64, 64, 32, 32)
"""The paper's hidden layers (section 5.1), each followed by a ReLU."""


@dataclass(frozen=True, kw_only=True)
class DQNConfig:
    """Everything that shapes a Double-DQN learner. Validated on construction.

    Step counts (``burn_in``, ``learn_every``, ``target_sync_every``, ``epsilon_decay_steps``) are
    counted in environment steps the agent has observed, as in the paper's code and CleanRL.
    """

    hidden_sizes: tuple[int, ...] = PAPER_HIDDEN_SIZES
    """Widths of the hidden layers, each followed by a ReLU. Default: the paper's six layers."""

    gamma: float = 0.95
    """Discount factor in [0, 1]. The paper's code uses 0.9, a horizon of about 10 steps; 0.95
    (about 20 steps, a straight run across the default arena) lets the goal reward of a target
    tens of steps away reach the first state. With a per-step shaping reward r the value of
    never finishing is about r / (1 - gamma), and it must stay below the goal's: the navigation
    task pays +0.1 a step for hovering near the target, worth 2 at 0.95 against its default
    +10 goal. (0.99 makes hovering worth 10: with the paper's +1 goal it learnt 0% greedy
    success, docs/RESULTS.md; ``fedclient.config`` warns of such a pair.)"""

    learning_rate: float = 1e-3
    """Adam step size (the paper's 1e-3)."""

    batch_size: int = 32
    """Transitions per gradient step (the paper's 32)."""

    buffer_size: int = 50_000
    """Replay capacity in transitions. The paper's code keeps 10,000 (50 full episodes); 50,000
    keeps a third of a 160,000-step run, so early exploration is not forgotten too soon."""

    burn_in: int = 1_000
    """Transitions collected before the first gradient step (>= ``batch_size``). The paper's code
    waits 10,000 steps, about 6% of a whole run, with no learning at all."""

    learn_every: int = 2
    """One gradient step every this many environment steps. The paper's code uses 3; 2 doubles
    the updates per sample at half the speed of 1 (the gradient step is the hot path)."""

    target_sync_every: int = 1_000
    """Update the target network every this many environment steps. The paper's code syncs every
    10,000 steps, at most 16 times in a run of 160,000 steps; 1,000 keeps the bootstrap target
    fresh enough to propagate rewards within a few hundred episodes."""

    tau: float = 1.0
    """Target update coefficient in (0, 1]: ``target <- tau * online + (1 - tau) * target`` at
    every sync. 1.0 is the paper's hard copy; a small value (e.g. 0.005 with
    ``target_sync_every=1``) is a Polyak average."""

    double_dqn: bool = True
    """Double-DQN target (next action chosen by the online net, valued by the target net), as in
    the paper. False gives the plain DQN target (max of the target net)."""

    loss: LossName = "mse"
    """TD loss: "mse" (the paper's) or "huber" (smooth L1 with delta 1, robust to large errors)."""

    max_grad_norm: float | None = 10.0
    """Clip the gradient's global L2 norm to this value before each Adam step; None disables it.
    The paper does not clip; 10 only bites on rare large early TD errors."""

    epsilon_schedule: EpsilonSchedule = "episode"
    """"episode": multiply epsilon by ``epsilon_decay`` after every episode (the paper's kind);
    "linear": go from ``epsilon_start`` to ``epsilon_end`` over ``epsilon_decay_steps`` steps."""

    epsilon_start: float = 1.0
    """Exploration rate before any decay, in [0, 1]."""

    epsilon_end: float = 0.05
    """Exploration floor, in [0, ``epsilon_start``]. The paper's code uses 0.1."""

    epsilon_decay: float = 0.995
    """Per-episode factor of the "episode" schedule, in (0, 1]. The paper's code uses 0.9992,
    which leaves epsilon at 0.53 after 800 episodes; 0.995 reaches 0.05 after about 600."""

    epsilon_decay_steps: int = 100_000
    """Length in steps of the "linear" schedule's ramp (ignored by the "episode" schedule)."""

    target_follows_global: bool = True
    """When a federated global model is set with ``set_weights``, also hard-copy it into the
    target network. Otherwise the target network would keep bootstrapping from the robot's own
    pre-round model, pulling the global model back toward it until the next sync."""

    seed: int = 0
    """Seed of the network initialisation, exploration and replay sampling (not of the env)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        positive = all(n >= 1 for n in self.hidden_sizes)
        require(positive, "hidden_sizes", "must be positive integers", self.hidden_sizes)
        require(0.0 <= self.gamma <= 1.0, "gamma", "must be in [0, 1]", self.gamma)
        require_positive("learning_rate", self.learning_rate)
        for name in ("batch_size", "learn_every", "target_sync_every", "epsilon_decay_steps"):
            require(getattr(self, name) >= 1, name, "must be >= 1", getattr(self, name))
        for name in ("buffer_size", "burn_in"):
            value = getattr(self, name)
            require(
                value >= self.batch_size, name, f"must be >= batch_size ({self.batch_size})", value
            )
        require(0.0 < self.tau <= 1.0, "tau", "must be in (0, 1]", self.tau)
        if self.max_grad_norm is not None:
            require_positive("max_grad_norm", self.max_grad_norm)
        require(
            0.0 <= self.epsilon_start <= 1.0,
            "epsilon_start",
            "must be in [0, 1]",
            self.epsilon_start,
        )
        require(
            0.0 <= self.epsilon_end <= self.epsilon_start,
            "epsilon_end",
            f"must be in [0, epsilon_start ({self.epsilon_start})]",
            self.epsilon_end,
        )
        require(
            0.0 < self.epsilon_decay <= 1.0,
            "epsilon_decay",
            "must be in (0, 1]",
            self.epsilon_decay,
        )
        require(self.seed >= 0, "seed", "must be >= 0", self.seed)

    @classmethod
    def paper(cls, **overrides: Any) -> DQNConfig:
        """The hyperparameters of the paper's public code, optionally with some fields changed."""
        values: dict[str, Any] = {
            "hidden_sizes": PAPER_HIDDEN_SIZES,
            "gamma": 0.9,
            "learning_rate": 1e-3,
            "batch_size": 32,
            "buffer_size": 10_000,
            "burn_in": 10_000,
            "learn_every": 3,
            "target_sync_every": 10_000,
            "tau": 1.0,
            "double_dqn": True,
            "loss": "mse",
            "max_grad_norm": None,
            "epsilon_schedule": "episode",
            "epsilon_start": 1.0,
            "epsilon_end": 0.1,
            "epsilon_decay": 0.9992,
        }
        values.update(overrides)
        return cls(**values)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> DQNConfig:
        """Build a config from plain data (a TOML table, JSON): lists become tuples.

        Unknown keys raise ``ValueError`` naming them, so a typo in a config file is not ignored.
        """
        return build_options(cls, values, owner="DQNConfig")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/TOML-ready data that ``from_mapping`` turns back into an equal config."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        data["hidden_sizes"] = list(self.hidden_sizes)
        return data


def epsilon_at(config: DQNConfig, *, steps: int, episodes: int) -> float:
    """Exploration rate after ``steps`` observed steps and ``episodes`` finished episodes."""
    if config.epsilon_schedule == "episode":
        return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes)
    fraction = min(1.0, steps / config.epsilon_decay_steps)
    return config.epsilon_start + fraction * (config.epsilon_end - config.epsilon_start)
