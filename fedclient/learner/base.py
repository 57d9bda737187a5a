"""The learner protocol: all the federated loop knows of the policy a robot trains.

A learner trains and evaluates a policy on a Gymnasium environment and exchanges its parameters
as named float32 numpy arrays. It knows nothing of gRPC, rounds or the loop's checkpoint: the
federated loop (``fedclient.federated``) drives it with these calls only::

    learner.set_weights(global_weights)          # start a round from the global model
    learner.set_proximal_anchor(global, mu)      # FedProx, if the server asks (optional)
    records = learner.train(env, episodes=E)     # local training: a budget of episodes/steps
    update = learner.get_weights()               # what the robot sends
    learner.save(directory) / learner.restore(directory)   # survive a restart
    learner.evaluate(env, episodes=200)          # the final model, without learning

Nothing here assumes a kind of algorithm: a value-based learner with a replay buffer (the
Double DQN, ``fedclient.learner.ddqn``), an on-policy one collecting rollouts, discrete or
continuous actions. A learner class also has a ``Config`` (the frozen dataclass of its
``[learner]`` options) and is built as ``cls(observation_space, action_space, config)``; it is
found by name through :mod:`fedclient.learner.registry`. ``docs/LEARNERS.md`` shows a complete
one in a few lines of torch (a test runs it through the real federated loop).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from fedrl.outcomes import rate, succeeded

log = logging.getLogger(__name__)

Weights = dict[str, npt.NDArray[np.float32]]
"""A model's parameters: name -> float32 array, in a fixed order (what the server averages)."""
Env = gym.Env[Any, Any]


@dataclass(frozen=True, kw_only=True)
class EpisodeRecord:
    """What happened in one episode."""

    episode: int
    """The learner's episode count after this episode (training) or the 0-based index of this
    evaluation episode."""
    total_return: float
    """Sum of the rewards (undiscounted)."""
    steps: int
    """Environment steps taken."""
    terminated: bool
    """The episode reached a terminal state of the task."""
    truncated: bool
    """The episode was cut short: by the environment's time limit or the end of a ``steps``
    budget."""
    outcome: str | None
    """``info.get("outcome")`` of the last step, if the environment reports one (None when a
    limit ended the episode and the environment said nothing)."""
    is_success: bool | None
    """``info.get("is_success")`` of the last step (Gymnasium's convention), if reported."""
    stats: Mapping[str, float] = field(default_factory=dict)
    """The learner's own figures at the episode's end, logged with it (the DDQN: epsilon, its
    mean loss and Q value; PPO: mean value and entropy, the latest update's losses)."""
    seconds: float = 0.0
    """Wall-clock time the episode took, learning included (0.0 if not measured)."""

    @property
    def succeeded(self) -> bool:
        """The episode reached its goal (``fedrl.outcomes.succeeded``)."""
        return succeeded(self.outcome, self.is_success)


EpisodeCallback = Callable[[EpisodeRecord, Sequence[EpisodeRecord]], None]
"""Called after every episode with its record and all records of this call so far. It may
raise to stop training early (the loop does when a round is abandoned): the learner must be
consistent after every episode."""


def success_rate(records: Sequence[EpisodeRecord]) -> float:
    """Fraction of ``records`` that succeeded (0.0 for none)."""
    return rate(r.succeeded for r in records)


def mean_return(records: Sequence[EpisodeRecord]) -> float:
    """Average undiscounted return (0.0 for no records)."""
    return sum(r.total_return for r in records) / len(records) if records else 0.0


@runtime_checkable
class Learner(Protocol):
    """What the federated loop and the ``fedclient`` commands need from a learner."""

    def get_weights(self) -> Weights:
        """The parameters to send: name -> float32 array (a copy), the same names every call."""

    def set_weights(self, weights: Mapping[str, npt.ArrayLike]) -> None:
        """Adopt the global model (names and shapes as :meth:`get_weights` returns them); other
        names or shapes are refused with an exception (the DDQN: ``ValueError``)."""

    def train(
        self,
        env: Env,
        *,
        episodes: int | None = None,
        steps: int | None = None,
        seed: int | None = None,
        on_episode: EpisodeCallback | None = None,
    ) -> list[EpisodeRecord]:
        """Learn on ``env`` for ``episodes`` episodes and/or ``steps`` steps (whichever ends
        first; at least one is given). ``seed`` seeds the first ``reset`` only. ``on_episode``
        is called after every episode and may raise (see :data:`EpisodeCallback`)."""

    def evaluate(
        self,
        env: Env,
        episodes: int,
        *,
        seed: int | None = None,
        on_episode: EpisodeCallback | None = None,
    ) -> list[EpisodeRecord]:
        """Run ``episodes`` episodes with the current policy, learning nothing and changing no
        state that training uses."""

    def save(self, directory: Path) -> None:
        """Write everything needed to continue exactly where it is into ``directory`` (new and
        empty, made by the caller); its files must be durable (fsynced) when this returns."""

    def restore(self, directory: Path) -> None:
        """Become exactly what :meth:`save` wrote into ``directory``."""

    def metrics(self) -> dict[str, float]:
        """Figures reported with each update (e.g. an exploration rate); may be empty."""


@dataclass(frozen=True, kw_only=True)
class ExportedPolicy:
    """A learner's greedy policy as one module, for ``fedclient export`` (ONNX, TorchScript)."""

    module: Any
    """A ``torch.nn.Module``: float32 observations ``(B, obs_dim)`` -> ``(action, values)``,
    the action as the environment takes it (int64 ``(B,)``, or float32 ``(B, A)`` within the
    action box) and ``values`` float32 ``(B, K)``, the network output it was chosen from."""
    values: str
    """What ``values`` holds: ``q_values``, ``logits`` or ``action_mean``."""
    normalisation: Mapping[str, Any] | None = None
    """The observation normalisation the module applies first (recorded in the file's
    metadata; None: observations go in as the environment gives them)."""


@runtime_checkable
class PolicyExporter(Protocol):
    """A learner whose policy can be exported (an optional part of the protocol)."""

    def export_policy(self) -> ExportedPolicy:
        """The current greedy policy as a module (sharing the learner's parameters)."""


@runtime_checkable
class ProximalLearner(Learner, Protocol):
    """A learner that supports FedProx (an optional part of the protocol)."""

    def set_proximal_anchor(self, weights: Mapping[str, npt.ArrayLike] | None, mu: float) -> None:
        """Add ``mu / 2 * ||w - weights||^2`` to the training loss until cleared with None."""


class LearnerType(Protocol):
    """A learner class: its options and its constructor (what the registry returns)."""

    Config: type[Any]
    """The frozen keyword-only dataclass of the ``[learner]`` options (``type`` excluded)."""

    def __call__(
        self, observation_space: gym.Space[Any], action_space: gym.Space[Any], config: Any, /
    ) -> Learner: ...


def checked_weights(
    weights: Mapping[str, npt.ArrayLike], shapes: Mapping[str, tuple[int, ...]]
) -> list[npt.NDArray[np.float32]]:
    """``weights`` as float32 copies in the order of ``shapes`` (name -> shape); a
    ``ValueError`` for missing or extra names, a wrong shape or non-finite values (what
    ``set_weights`` refuses)."""
    missing = [name for name in shapes if name not in weights]
    extra = sorted(set(weights) - set(shapes))
    if missing or extra:
        raise ValueError(
            f"weights do not match the network: missing {missing or 'none'}, "
            f"extra {extra or 'none'}"
        )
    arrays = []
    for name, shape in shapes.items():
        array = np.array(weights[name], dtype=np.float32)  # a copy
        if array.shape != tuple(shape):
            raise ValueError(f"weight {name} has shape {array.shape}, expected {tuple(shape)}")
        if not np.isfinite(array).all():
            raise ValueError(f"weight {name} has non-finite values")
        arrays.append(array)
    return arrays


def check_budget(episodes: int | None, steps: int | None) -> None:
    """``ValueError`` unless at least one of the budgets is given and each is a positive int."""
    if episodes is None and steps is None:
        raise ValueError("train needs episodes or steps (or both)")
    check_positive("episodes", episodes)
    check_positive("steps", steps)


def check_positive(name: str, value: int | None) -> None:
    """``value`` (if given) must be a positive integer."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


class ConfigChanged(ValueError):
    """A restored learner state was saved with options that cannot change when a run resumes
    (the network's shape): not damage, so the checkpoint is not to be moved away for it."""


def check_restored_config(
    configured: Any, restored: Any, *, fixed: Collection[str], where: Path
) -> None:
    """Compare the ``[learner]`` options a learner was built with (``configured``, the
    robot's file) with those its saved state in ``where`` was made with (``restored``, which
    the learner keeps: its optimiser, replay buffer and counters were made with them).

    A difference in a ``fixed`` field (one that shapes the weights) is a
    :class:`ConfigChanged`: the run's other models, the global ones included, have the saved
    shape, and a model check built from the file would refuse every one of them. Any other
    difference is logged as a warning naming the fields, so an edited file is not silently
    ignored.
    """
    names = [f.name for f in dataclasses.fields(configured) if f.init]
    changed = [n for n in names if getattr(configured, n) != getattr(restored, n, None)]
    if not changed:
        return
    diffs = ", ".join(
        f"{n} = {getattr(configured, n)!r} (saved: {getattr(restored, n, None)!r})" for n in changed
    )
    refused = [n for n in changed if n in fixed]
    if refused:
        raise ConfigChanged(
            f"{where}: the [learner] option(s) {', '.join(refused)} cannot change when a run "
            f"resumes (they shape the network its models share); configured {diffs}. Set "
            "them back to the saved values, or move the checkpoint away to start this robot "
            "afresh"
        )
    log.warning(
        "%s: resuming with the [learner] options the checkpoint was saved with; the robot "
        "file's differ and are not used: %s (run_config.json records the saved ones)",
        where,
        diffs,
    )
