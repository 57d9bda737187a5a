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

The same rule (:func:`weights_problem` on :func:`probe_observations`) guards the other ways a
model reaches a base: ``fedclient export`` refuses such a model, ``fedclient eval --model``
refuses to run it, and :class:`fedclient.onnx_policy.OnnxPolicy` runs an exported file on the
probes before any bridge is built.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from fedclient.config import RobotConfig
from fedclient.learner import make_learner
from fedclient.learner.base import Env, Learner

PROBES = 64
"""Probe observations a model's outputs must be finite on."""


@runtime_checkable
class OutputProbe(Protocol):
    """A learner that can show its policy's raw outputs (optional; the DDQN's Q-values)."""

    def outputs(self, observations: npt.ArrayLike) -> npt.NDArray[Any]:
        """The raw outputs for a batch of observations."""


def probe_observations(space: gym.Space[Any], seed: int = 0) -> npt.NDArray[Any]:
    """:data:`PROBES` observations sampled from ``space`` with ``seed`` (on a copy: the
    caller's space keeps its own random state), stacked as one batch."""
    space = copy.deepcopy(space)
    space.seed(seed)
    return np.stack([np.asarray(space.sample()) for _ in range(PROBES)])


def weights_problem(
    learner: Learner, weights: Mapping[str, npt.NDArray[Any]], probes: npt.NDArray[Any]
) -> str | None:
    """Why ``weights`` must not drive a base, or None if they are fit; ``learner`` is given the
    weights (so it holds them afterwards when they were fit)."""
    for name, array in weights.items():
        if np.asarray(array).dtype.kind != "f" or not np.isfinite(array).all():
            return f"tensor {name!r} is not finite floating point"
    try:
        learner.set_weights(weights)
    except (ValueError, TypeError, KeyError) as exc:
        return str(exc)
    probe = learner if isinstance(learner, OutputProbe) else None
    if probe is not None and not np.isfinite(probe.outputs(probes)).all():
        return "it gives non-finite outputs (Q-values, policy or value) on probe observations"
    return None


class ModelCheck:
    """Checks candidate weights on a scratch copy of the robot's learner."""

    def __init__(self, cfg: RobotConfig, env: Env, learner: Learner, seed: int = 0) -> None:
        self._scratch = make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        )
        self._probes = probe_observations(env.observation_space, seed)
        self.expected_bytes = sum(w.nbytes for w in learner.get_weights().values())
        """Size of the robot's own model: a download may be at most twice this (float64)."""

    def problem(self, weights: Mapping[str, npt.NDArray[Any]]) -> str | None:
        """Why ``weights`` must not be used, or None if they are fit."""
        return weights_problem(self._scratch, weights, self._probes)
