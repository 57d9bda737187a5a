"""What a tool that runs robots may change in a robot's run (``fedsim`` does, for experiments).

A production robot runs with no hooks: ``fedclient`` installs none and its TOML has no key for
them. ``fedsim``'s own robot entry point (``python -m fedsim.robot``) installs an update
transform for Byzantine robots, an environment wrapper for stragglers and a progress observer
(the fleet's progress display reads what it writes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fedclient.learner.base import Env, Weights
from fedclient.progress import ProgressObserver

UpdateTransform = Callable[[Weights, Weights], Weights]
"""``(trained, base) -> sent``: what the robot sends instead of its trained weights, given the
global weights ``base`` its round started from."""
EnvWrapper = Callable[[Env], Env]
"""Wraps the environment the robot trains on (evaluation uses the plain one)."""


@dataclass(frozen=True, kw_only=True)
class Hooks:
    """The hooks of one robot's run (all optional)."""

    transform_update: UpdateTransform | None = None
    """Applied to every update before it is checkpointed and pushed."""
    wrap_training_env: EnvWrapper | None = None
    """Applied once to the training environment."""
    progress: ProgressObserver | None = None
    """Told where training and evaluation stand after every episode."""

    def training_env(self, env: Env) -> Env:
        """The environment to train on: ``env``, wrapped if a wrapper is installed."""
        return env if self.wrap_training_env is None else self.wrap_training_env(env)

    def update(self, trained: Weights, base: Weights) -> Weights:
        """The weights to send for ``trained`` (built on ``base``)."""
        return trained if self.transform_update is None else self.transform_update(trained, base)
