"""fedsim's experiments, as the hooks a robot's federated loop accepts (``fedclient.hooks``).

* Byzantine robots: :func:`attack` is an update transform: instead of its trained weights the
  robot sends ``sign_flip`` (the delta reversed), ``scale`` (the delta times ``scale``),
  ``noise`` (Gaussian noise of ``scale`` times the delta's spread added), ``nan`` (all NaN) or
  ``random`` (a freshly initialised network's weights).
* Stragglers: :class:`Straggler` wraps the training environment and waits ``delay`` wall-clock
  seconds after every episode (the evaluation is not slowed).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from fedclient.hooks import UpdateTransform
from fedclient.learner.base import Env, Weights

ATTACKS = ("none", "sign_flip", "scale", "noise", "nan", "random")


def attack(
    kind: str, *, scale: float, rng: np.random.Generator, fresh: Callable[[], Weights]
) -> UpdateTransform | None:
    """The update a Byzantine robot sends (see the module docstring); None for ``"none"``.

    ``rng`` draws the noise; ``fresh`` returns a freshly initialised model's weights (called
    once, the first time the ``random`` attack needs them).
    """
    if kind not in ATTACKS:
        raise ValueError(f"attack must be one of {', '.join(ATTACKS)}, got {kind!r}")
    if kind == "none":
        return None
    cache: list[Weights] = []

    def transform(weights: Weights, base: Weights) -> Weights:
        out: Weights = {}
        for name, w in weights.items():
            delta = w - base[name]
            if kind == "sign_flip":
                out[name] = base[name] - delta
            elif kind == "scale":
                out[name] = base[name] + scale * delta
            elif kind == "noise":
                std = float(np.std(delta)) or 1e-3
                out[name] = w + rng.normal(0.0, scale * std, size=w.shape).astype(np.float32)
            elif kind == "nan":
                out[name] = np.full_like(w, np.nan)
            else:  # "random": a freshly initialised network
                if not cache:
                    cache.append(fresh())
                out[name] = cache[0][name]
        return out

    return transform


class Straggler(gym.Wrapper[Any, Any, Any, Any]):
    """Waits ``delay`` seconds after every episode's last step: a slower robot."""

    def __init__(self, env: Env, delay: float) -> None:
        super().__init__(env)
        if not delay >= 0:
            raise ValueError(f"delay must be >= 0 seconds, got {delay!r}")
        self.delay = delay

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if (terminated or truncated) and self.delay:
            time.sleep(self.delay)
        return obs, reward, terminated, truncated, info


def straggler(delay: float) -> Callable[[Env], Env] | None:
    """The environment wrapper of a robot ``delay`` seconds slower per episode (None for 0)."""
    if delay == 0:
        return None
    return lambda env: Straggler(env, delay)
