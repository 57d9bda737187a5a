"""Configured aggregation rules: the pure functions of ``aggregators`` bound to their parameters.

A strategy holds one ``Aggregator``. Each is a frozen keyword-only dataclass validated on
construction (``ValueError`` naming the field), exposes ``min_updates`` (the smallest batch it
can aggregate, so buffered strategies can check their buffer size up front) and is called with
the batch's deltas, their sample counts and, for rules with ``uses_history``, the previous
aggregate.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from fedserver.strategies import aggregators as agg
from fedserver.strategies.base import Weights


class Aggregator(ABC):
    """How a batch of deltas becomes one pseudo-gradient."""

    name: ClassVar[str]
    uses_history: ClassVar[bool] = False
    """Whether ``__call__`` wants the previous aggregate (the strategy keeps and persists it)."""

    def min_updates(self) -> int:
        """Smallest batch this rule accepts."""
        return 1

    @abstractmethod
    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        """Aggregate ``deltas`` (raises ``AggregationError`` when the batch does not qualify)."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True, kw_only=True)
class Mean(Aggregator):
    """FedAvg's mean of the deltas."""

    name: ClassVar[str] = "mean"
    weighted: bool = False
    """Weight each delta by its ``num_samples`` (False: uniform, as in the seed paper)."""

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.fedavg(deltas, [float(s) for s in num_samples] if self.weighted else None)


@dataclass(frozen=True, kw_only=True)
class Median(Aggregator):
    """Coordinate-wise median (tolerates any f < n/2)."""

    name: ClassVar[str] = "median"

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.coordinate_median(deltas)


@dataclass(frozen=True, kw_only=True)
class TrimmedMean(Aggregator):
    """Coordinate-wise beta-trimmed mean (tolerates f <= floor(beta * n))."""

    name: ClassVar[str] = "trimmed_mean"
    beta: float = 0.1
    """Fraction trimmed from each end, in [0, 0.5)."""

    def __post_init__(self) -> None:
        _require(0.0 <= self.beta < 0.5, f"beta must be in [0, 0.5), got {self.beta}")

    def min_updates(self) -> int:
        return agg.min_trimmed_updates(self.beta)

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.trimmed_mean(deltas, self.beta)


@dataclass(frozen=True, kw_only=True)
class Krum(Aggregator):
    """Krum (m=1) or Multi-Krum (mean of the m best-scored deltas); needs n > 2f + 2."""

    name: ClassVar[str] = "krum"
    f: int = 1
    """Faulty updates tolerated."""
    m: int | None = 1
    """Updates averaged; None means n - f (the largest Multi-Krum allows)."""

    def __post_init__(self) -> None:
        _require(self.f >= 0, f"f must be >= 0, got {self.f}")
        _require(self.m is None or self.m >= 1, f"m must be >= 1 or None, got {self.m}")

    def min_updates(self) -> int:
        return max(2 * self.f + 3, (self.m or 0) + self.f)

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.krum(deltas, self.f, self.m)


@dataclass(frozen=True, kw_only=True)
class Bulyan(Aggregator):
    """Bulyan over Krum; needs n >= 4f + 3."""

    name: ClassVar[str] = "bulyan"
    f: int = 1
    """Faulty updates tolerated."""

    def __post_init__(self) -> None:
        _require(self.f >= 0, f"f must be >= 0, got {self.f}")

    def min_updates(self) -> int:
        return 4 * self.f + 3

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.bulyan(deltas, self.f)


@dataclass(frozen=True, kw_only=True)
class GeometricMedian(Aggregator):
    """Smoothed geometric median by Weiszfeld iterations (RFA); tolerates f < n/2."""

    name: ClassVar[str] = "geomed"
    weighted: bool = False
    """Weight each delta by its ``num_samples`` in the objective."""
    eps: float = 1e-6
    """Smoothing nu: distances below it count as it (same units as update L2 norms)."""
    max_iter: int = 100
    """Weiszfeld iterations at most (each is O(n^2) once the Gram matrix is built)."""
    tol: float = 1e-8
    """Stop when the objective improves by less than this fraction."""

    def __post_init__(self) -> None:
        _require(math.isfinite(self.eps) and self.eps > 0, f"eps must be > 0, got {self.eps}")
        _require(self.max_iter >= 1, f"max_iter must be >= 1, got {self.max_iter}")
        _require(math.isfinite(self.tol) and self.tol >= 0, f"tol must be >= 0, got {self.tol}")

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        weights = [float(s) for s in num_samples] if self.weighted else None
        return agg.geometric_median(
            deltas, weights, eps=self.eps, max_iter=self.max_iter, tol=self.tol
        )


@dataclass(frozen=True, kw_only=True)
class CenteredClip(Aggregator):
    """Centered clipping around the previous aggregate (zero update in the first round)."""

    name: ClassVar[str] = "centered_clip"
    uses_history: ClassVar[bool] = True
    tau: float = 1.0
    """Clipping radius, in the units of update L2 norms."""
    iters: int = 3
    """Clipping iterations per aggregation (the result moves at most iters * tau)."""

    def __post_init__(self) -> None:
        _require(math.isfinite(self.tau) and self.tau > 0, f"tau must be > 0, got {self.tau}")
        _require(self.iters >= 1, f"iters must be >= 1, got {self.iters}")

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        return agg.centered_clip(deltas, self.tau, previous, self.iters)
