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

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from fedserver.strategies.base import AggregationError, ClientUpdate, Strategy, Weights
from fedserver.strategies.optimisers import SGD, ServerOptimiser
from fedserver.strategies.rules import Aggregator, Mean
from fedserver.strategies.staleness import PolynomialStaleness, StalenessFunction
from fedserver.strategies.synchronous import (
    PseudoGradientStrategy,
    check_proximal_mu,
    proximal_config,
)

DEFAULT_MAX_STALENESS = 20
"""Versions behind beyond which asynchronous strategies reject an update by default."""


def _check_max_staleness(max_staleness: int | None) -> None:
    if max_staleness is not None and max_staleness < 0:
        raise ValueError(f"max_staleness must be >= 0 or None, got {max_staleness}")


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

    alpha: float = 0.6
    """Base mixing weight, in (0, 1]."""
    staleness: StalenessFunction = field(default_factory=PolynomialStaleness)
    """s(t), scaling alpha for stale updates."""
    max_staleness: int | None = DEFAULT_MAX_STALENESS
    """Updates more versions behind are rejected (None: never)."""
    proximal_mu: float = 0.0
    """Proximal weight announced to clients (FedAsync's rho; 0: none)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alpha) and 0 < self.alpha <= 1):
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        _check_max_staleness(self.max_staleness)
        check_proximal_mu(self.proximal_mu)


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

    buffer_size: int = 10
    """Updates per aggregation (B)."""
    aggregator: Aggregator = field(default_factory=Mean)
    """Rule over the buffer (default: mean, as in the paper; robust rules for robust async)."""
    optimiser: ServerOptimiser = field(default_factory=SGD)
    """Server optimiser; SGD's lr is FedBuff's server learning rate eta."""
    staleness: StalenessFunction = field(default_factory=PolynomialStaleness)
    """s(t) scaling each delta (default 1/sqrt(1 + t), as in the paper)."""
    max_staleness: int | None = DEFAULT_MAX_STALENESS
    """Updates more versions behind are rejected (None: never)."""
    proximal_mu: float = 0.0
    """FedProx mu announced to clients (0: none)."""

    def __post_init__(self) -> None:
        if self.buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {self.buffer_size}")
        needed = self.aggregator.min_updates()
        if self.buffer_size < needed:
            raise ValueError(
                f"buffer_size={self.buffer_size} is too small for aggregator "
                f"{self.aggregator!r}, which needs at least {needed} updates"
            )
        _check_max_staleness(self.max_staleness)
        check_proximal_mu(self.proximal_mu)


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
