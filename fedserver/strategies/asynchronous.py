"""Asynchronous strategies: FedAsync (mix each update in on arrival) and FedBuff (buffer B).

The server tracks each update's base version; ``staleness`` is how many global versions were
published since. Updates beyond ``max_staleness`` are rejected (``accepts_staleness`` is False;
``None`` means no limit), the others are down-weighted by a staleness function ``s``.

* FedAsync (Xie et al. 2019), per update: ``a_t = alpha * s(staleness)``;
  ``w <- (1 - a_t) w + a_t w_client``. It mixes the client's *model*, not its delta, as in the
  paper: the client's base may be older than the current ``w``.
* FedBuff (Nguyen et al. 2022), once ``buffer_size`` updates wait:
  ``g = aggregate([s(staleness_i) delta_i])`` (the mean, or a robust rule), ``w <- w + eta g``
  (or any server optimiser).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from fedserver.strategies.aggregators import Aggregator
from fedserver.strategies.base import AggregationError, ClientUpdate, Strategy, Weights
from fedserver.strategies.optimisers import ServerOptimiser
from fedserver.strategies.params import check_params, component, param
from fedserver.strategies.staleness import PolynomialStaleness, StalenessFunction
from fedserver.strategies.synchronous import (
    PseudoGradientStrategy,
    aggregator_component,
    optimiser_component,
    proximal_config,
    proximal_mu_param,
)

DEFAULT_MAX_STALENESS = 20
"""Versions behind beyond which asynchronous strategies reject an update by default."""


def _max_staleness() -> Any:
    """``max_staleness`` of the asynchronous strategies (declared once for both)."""
    return param(
        DEFAULT_MAX_STALENESS, low=0, help="reject updates more versions behind (none: never)"
    )


def staleness_component() -> Any:
    """The staleness function s(t) of the asynchronous strategies (default 1/sqrt(1 + t))."""
    return component(PolynomialStaleness, name="staleness", help="staleness function s(t)")


def mixing_weight(alpha: float, staleness_fn: StalenessFunction, staleness: int) -> float:
    """FedAsync's ``a_t = alpha * s(staleness)``."""
    return alpha * staleness_fn(staleness)


def mix(global_weights: Weights, client_weights: Weights, a: float) -> Weights:
    """``(1 - a) * global + a * client`` per tensor, in the global weights' dtypes."""
    out: Weights = []
    for g, c in zip(global_weights, client_weights, strict=True):
        if g.shape != c.shape:
            raise AggregationError(f"client tensor shape {c.shape} != global shape {g.shape}")
        mixed = np.multiply(g, 1.0 - a)
        mixed += np.multiply(c, a)
        out.append(mixed.astype(g.dtype, copy=False))
    return out


@dataclass(frozen=True, kw_only=True)
class FedAsyncConfig:
    """FedAsync: every update mixed into the global model as it arrives."""

    alpha: float = param(0.6, low=0.0, high=1.0, low_open=True, help="FedAsync base mixing weight")
    """Base mixing weight, in (0, 1]."""
    staleness: StalenessFunction = staleness_component()
    """s(t), scaling alpha for stale updates."""
    max_staleness: int | None = _max_staleness()
    """Updates more versions behind are rejected (None: never)."""
    proximal_mu: float = proximal_mu_param()
    """Proximal weight announced to clients (FedAsync's rho; 0: none)."""

    def __post_init__(self) -> None:
        check_params(self)


class FedAsync(Strategy):
    """FedAsync; called with one update (buffer 1). Several are mixed in one after another."""

    name: ClassVar[str] = "fedasync"
    synchronous: ClassVar[bool] = False

    def __init__(self, config: FedAsyncConfig | None = None) -> None:
        self.config = config or FedAsyncConfig()
        self.buffer_size = 1
        self.max_staleness = self.config.max_staleness

    def __repr__(self) -> str:
        return f"FedAsync({self.config!r})"

    def aggregate(self, global_weights: Weights, updates: Sequence[ClientUpdate]) -> Weights:
        if not updates:
            raise AggregationError("no updates to aggregate")
        weights = global_weights
        for update in updates:
            if not self.accepts_staleness(update.staleness):
                raise AggregationError(
                    f"update from {update.client_id!r} is {update.staleness} versions stale; "
                    f"fedasync accepts at most {self.max_staleness}"
                )
            a = mixing_weight(self.config.alpha, self.config.staleness, update.staleness)
            weights = mix(weights, update.weights, a)
        return weights

    def client_config(self) -> dict[str, float]:
        return proximal_config(self.config.proximal_mu)


@dataclass(frozen=True, kw_only=True)
class FedBuffConfig:
    """FedBuff: aggregate staleness-scaled deltas once ``buffer_size`` of them wait."""

    buffer_size: int = param(10, low=1, help="updates per FedBuff aggregation")
    """Updates per aggregation (B)."""
    aggregator: Aggregator = aggregator_component()
    """Rule over the buffer (default: mean, as in the paper; robust rules for robust async)."""
    optimiser: ServerOptimiser = optimiser_component()
    """Server optimiser; SGD's lr is FedBuff's server learning rate eta."""
    staleness: StalenessFunction = staleness_component()
    """s(t) scaling each delta (default 1/sqrt(1 + t), as in the paper)."""
    max_staleness: int | None = _max_staleness()
    """Updates more versions behind are rejected (None: never)."""
    proximal_mu: float = proximal_mu_param()
    """FedProx mu announced to clients (0: none)."""

    def __post_init__(self) -> None:
        check_params(self)
        needed = self.aggregator.min_updates()
        if self.buffer_size < needed:
            raise ValueError(
                f"buffer_size={self.buffer_size} is too small for aggregator "
                f"{self.aggregator!r}, which needs at least {needed} updates"
            )


class FedBuff(PseudoGradientStrategy):
    """FedBuff, optionally with a robust aggregator and an adaptive server optimiser."""

    name: ClassVar[str] = "fedbuff"
    synchronous: ClassVar[bool] = False

    def __init__(self, config: FedBuffConfig | None = None) -> None:
        self.config = config or FedBuffConfig()
        super().__init__(
            aggregator=self.config.aggregator,
            optimiser=self.config.optimiser,
            staleness=self.config.staleness,
            proximal_mu=self.config.proximal_mu,
        )
        self.buffer_size = self.config.buffer_size
        self.max_staleness = self.config.max_staleness
