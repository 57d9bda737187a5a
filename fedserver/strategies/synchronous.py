"""Strategies built from an aggregator and a server optimiser; synchronous FedAvg.

``PseudoGradientStrategy`` is the composition shared by synchronous rounds (``FedAvg``) and
buffered asynchronous aggregation (``FedBuff``, in ``asynchronous``):

    g     = aggregator([s(staleness_i) * delta_i for each update i], num_samples)
    w_new = optimiser.step(w, g)

The batch is put in (client id, staleness) order first, so the order updates arrived in
changes no bit of the result. It owns the optimiser state and, for
history-using aggregators (centered clipping), the previous aggregate, and exposes both
through ``state_dict``. State changes only when ``aggregate``
succeeds, so a failed batch leaves the strategy exactly as it was.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, cast

import numpy as np

from fedserver.strategies.aggregators import Aggregator, Mean
from fedserver.strategies.base import AggregationError, Array, ClientUpdate, Strategy, Weights
from fedserver.strategies.lazy import LazyTensor
from fedserver.strategies.optimisers import SGD, OptState, ServerOptimiser
from fedserver.strategies.params import check_params, component, param
from fedserver.strategies.staleness import ConstantStaleness, StalenessFunction

OPT_PREFIX = "opt."
PREVIOUS_PREFIX = "agg.previous."


def proximal_mu_param() -> Any:
    """FedProx's mu (declared once for every strategy config)."""
    return param(0.0, low=0.0, help="FedProx mu announced to clients (0: no proximal term)")


def aggregator_component() -> Any:
    """The ``aggregator`` of the pseudo-gradient strategies (default: the paper's mean)."""
    return component(
        Mean, name="aggregator", help="rule that turns a batch of deltas into one pseudo-gradient"
    )


def optimiser_component() -> Any:
    """The ``server_opt`` of the pseudo-gradient strategies (default: SGD with lr 1)."""
    return component(SGD, name="server_opt", help="server optimiser applied to the pseudo-gradient")


def proximal_config(mu: float) -> dict[str, float]:
    """What a strategy announces to clients for FedProx: ``{"proximal_mu": mu}`` when mu > 0.

    The client's learner adds ``(mu / 2) * ||w - w_global||^2`` to its loss (Li et al. 2020).
    """
    return {"proximal_mu": mu} if mu > 0 else {}


def _scaled(delta: Weights, factor: float) -> Weights:
    """``delta * factor`` in its dtypes; a lazy delta stays lazy (``fedserver.strategies.lazy``)."""
    if factor == 1.0:
        return delta
    return [
        cast(Array, t.times(factor))
        if isinstance(t, LazyTensor)
        else np.multiply(t, factor).astype(t.dtype, copy=False)
        for t in delta
    ]


class PseudoGradientStrategy(Strategy):
    """Aggregator + server optimiser + staleness scaling (see the module docstring)."""

    def __init__(
        self,
        *,
        aggregator: Aggregator,
        optimiser: ServerOptimiser,
        staleness: StalenessFunction,
        proximal_mu: float,
    ) -> None:
        self.aggregator = aggregator
        self.optimiser = optimiser
        self.staleness = staleness
        self.proximal_mu = proximal_mu
        self._opt_state: OptState = {}
        self._previous: Weights | None = None

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(aggregator={self.aggregator!r}, optimiser={self.optimiser!r}, "
            f"staleness={self.staleness!r}, proximal_mu={self.proximal_mu})"
        )

    def aggregate(self, global_weights: Weights, updates: Sequence[ClientUpdate]) -> Weights:
        if not updates:
            raise AggregationError("no updates to aggregate")
        for update in updates:
            if not self.accepts_staleness(update.staleness):
                raise AggregationError(
                    f"update from {update.client_id!r} is {update.staleness} versions stale; "
                    f"{self.name} accepts at most {self.max_staleness}"
                )
        # (a client has at most one update per base version in a batch: a total order, so
        # arrival order changes no bit of the result)
        ordered = sorted(updates, key=lambda u: (u.client_id, u.staleness))
        deltas = [_scaled(u.delta, self.staleness(u.staleness)) for u in ordered]
        pseudo_grad = self.aggregator(deltas, [u.num_samples for u in ordered], self._previous)
        return self.apply(global_weights, pseudo_grad)

    def stream_weights(self, num_samples: int, staleness: int) -> tuple[float, float] | None:
        """With the mean rule: the update's ``(c_i, t_i)`` in the running sum
        (``fedserver.strategies.streaming``); None with any other rule."""
        if not isinstance(self.aggregator, Mean):
            return None
        weight = float(num_samples) if self.aggregator.weighted else 1.0
        return weight * self.staleness(staleness), weight

    def apply(self, global_weights: Weights, pseudo_grad: Weights) -> Weights:
        new_weights, new_state = self.optimiser.step(global_weights, pseudo_grad, self._opt_state)
        self._opt_state = new_state
        if self.aggregator.uses_history:
            self._previous = pseudo_grad
        return new_weights

    def state_dict(self) -> dict[str, Array]:
        state = {OPT_PREFIX + key: value.copy() for key, value in self._opt_state.items()}
        for i, tensor in enumerate(self._previous or []):
            state[f"{PREVIOUS_PREFIX}{i}"] = tensor.copy()
        return state

    def state_identity(self) -> dict[str, str]:
        """The server optimiser, and the aggregator if it keeps the previous aggregate: the
        rest of the configuration (the rule, learning rates, decays) may change between
        restarts without making the state wrong."""
        history = {"history": self.aggregator.name} if self.aggregator.uses_history else {}
        return {"server_opt": self.optimiser.name, **history}

    def load_state_dict(self, state: dict[str, Array]) -> None:
        unknown = [k for k in state if not k.startswith((OPT_PREFIX, PREVIOUS_PREFIX))]
        if unknown:
            raise ValueError(f"unknown state keys for strategy {self.name!r}: {sorted(unknown)}")
        opt_state = {k[len(OPT_PREFIX) :]: v for k, v in state.items() if k.startswith(OPT_PREFIX)}
        self.optimiser.validate_state(opt_state)
        previous = {k: v for k, v in state.items() if k.startswith(PREVIOUS_PREFIX)}
        if previous and not self.aggregator.uses_history:
            raise ValueError(f"aggregator {self.aggregator.name!r} keeps no previous aggregate")
        expected = {f"{PREVIOUS_PREFIX}{i}" for i in range(len(previous))}
        if set(previous) != expected:
            raise ValueError(f"previous-aggregate keys must be {sorted(expected)}")
        self._opt_state = {k: np.array(v) for k, v in opt_state.items()}
        ordered = [np.array(previous[f"{PREVIOUS_PREFIX}{i}"]) for i in range(len(previous))]
        self._previous = ordered or None

    def client_config(self) -> dict[str, float]:
        return proximal_config(self.proximal_mu)


@dataclass(frozen=True, kw_only=True)
class FedAvgConfig:
    """Synchronous rounds: one aggregation per round of staleness-0 updates."""

    aggregator: Aggregator = aggregator_component()
    """Batch rule (default: uniform mean, as in the seed paper)."""
    optimiser: ServerOptimiser = optimiser_component()
    """Server optimiser (default: SGD with lr 1, i.e. plain FedAvg)."""
    proximal_mu: float = proximal_mu_param()
    """FedProx mu announced to clients (0: no proximal term)."""

    def __post_init__(self) -> None:
        check_params(self)


class FedAvg(PseudoGradientStrategy):
    """Synchronous FedAvg and its variants: FedAvgM, FedAdam, FedYogi, FedAdagrad, FedProx,
    and robust rounds (median, trimmed mean, Krum, Bulyan, geometric median, centered clip)."""

    name: ClassVar[str] = "fedavg"
    synchronous: ClassVar[bool] = True

    def __init__(self, config: FedAvgConfig | None = None) -> None:
        self.config = config or FedAvgConfig()
        super().__init__(
            aggregator=self.config.aggregator,
            optimiser=self.config.optimiser,
            staleness=ConstantStaleness(),
            proximal_mu=self.config.proximal_mu,
        )
        self.buffer_size = 1
        self.max_staleness = 0
