"""Is a global model fit to drive this robot? Checked before it replaces the robot's own.

A model from the server (or from a man in the middle, or a poisoned aggregation) is refused
when its tensors do not fit the robot's learner (names, shapes: the learner's ``set_weights``
refuses them on a scratch copy), hold NaN/Inf, or, for a learner that can show its raw outputs
(:class:`OutputProbe`; the DDQN's Q-values, PPO's policy head and value), give non-finite
outputs on a fixed set of probe observations: finite 1e30 weights pass the first checks but
give NaN Q-values, and argmax then picks action 0, "forward", every step. Large but finite
outputs still rank actions, so they are not refused: whether a model is any good is the
aggregation's business (robust strategies), not this check's. A refused model is logged;
the robot keeps its last good one.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from fedclient.config import RobotConfig
from fedclient.learner import make_learner
from fedclient.learner.base import Env, Learner

PROBES = 64


@runtime_checkable
class OutputProbe(Protocol):
    """A learner that can show its policy's raw outputs (optional; the DDQN's Q-values)."""

    def outputs(self, observations: npt.ArrayLike) -> npt.NDArray[Any]:
        """The raw outputs for a batch of observations."""


class ModelCheck:
    """Checks candidate weights on a scratch copy of the robot's learner."""

    def __init__(self, cfg: RobotConfig, env: Env, learner: Learner, seed: int = 0) -> None:
        self._scratch = make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        )
        space = copy.deepcopy(env.observation_space)  # (sampling must not touch the env's)
        space.seed(seed)
        self._probes = np.stack([np.asarray(space.sample()) for _ in range(PROBES)])
        self.expected_bytes = sum(w.nbytes for w in learner.get_weights().values())
        """Size of the robot's own model: a download may be at most twice this (float64)."""

    def problem(self, weights: Mapping[str, npt.NDArray[Any]]) -> str | None:
        """Why ``weights`` must not be used, or None if they are fit."""
        for name, array in weights.items():
            if np.asarray(array).dtype.kind != "f" or not np.isfinite(array).all():
                return f"tensor {name!r} is not finite floating point"
        try:
            self._scratch.set_weights(weights)
        except (ValueError, TypeError, KeyError) as exc:
            return str(exc)
        probe = self._scratch if isinstance(self._scratch, OutputProbe) else None
        if probe is not None and not np.isfinite(probe.outputs(self._probes)).all():
            return "it gives non-finite outputs (Q-values, policy or value) on probe observations"
        return None
