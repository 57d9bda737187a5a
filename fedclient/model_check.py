"""Is a global model fit to drive this robot? Checked before it replaces the robot's own.

A model from the server (or from a man in the middle, or a poisoned aggregation) is refused
when its tensors do not match the robot's network (names, shapes), hold NaN/Inf, or produce
Q-values that are not finite on a fixed set of probe observations (finite 1e30 weights pass
the first checks but give NaN Q-values, and argmax then picks action 0, "forward", every
step). Large but finite Q-values still rank actions, so they are not refused: whether a model
is any good is the aggregation's business (robust strategies), not this check's. A refused
model is logged; the robot keeps its last good one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from fedclient.learner import DQNAgent

PROBES = 64


class ModelCheck:
    """Checks candidate weights on a scratch copy of the robot's network."""

    def __init__(self, env: Any, agent: DQNAgent, seed: int = 0) -> None:
        self._scratch = DQNAgent(agent.obs_shape, agent.n_actions, agent.config)
        space = env.observation_space
        space.seed(seed)
        self._probes = np.stack([space.sample() for _ in range(PROBES)]).astype(np.float32)
        self.expected_bytes = sum(w.nbytes for w in agent.get_weights().values())
        """Size of the robot's own model: a download may be at most twice this (float64)."""

    def problem(self, weights: Mapping[str, npt.NDArray[Any]]) -> str | None:
        """Why ``weights`` must not be used, or None if they are fit."""
        try:
            self._scratch.set_weights(weights)
        except ValueError as exc:
            return str(exc)
        if not np.isfinite(self._scratch.q_values(self._probes)).all():
            return "it gives non-finite Q-values"
        return None
