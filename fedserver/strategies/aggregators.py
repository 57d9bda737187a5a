"""The aggregators: the pure functions of ``aggregate`` bound to their parameters.

A strategy holds one ``Aggregator``. Each is a frozen keyword-only dataclass whose parameters
are declared on its fields (``fedserver.strategies.params``: type, default, range, help, all
in one place) and validated on construction (``ValueError`` naming the field). It exposes
``min_updates`` (the smallest batch it can aggregate, so buffered strategies can check their
buffer size up front) and is called with the batch's deltas, their sample counts and, for rules
with ``uses_history``, the previous aggregate.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from fedrl.options import require
from fedserver.strategies import aggregate as agg
from fedserver.strategies.base import Weights
from fedserver.strategies.params import check_params, param


class Batch(NamedTuple):
    """What an aggregator is given: the deltas, their sample counts, the previous aggregate."""

    deltas: Sequence[Weights]
    num_samples: Sequence[int]
    previous: Weights | None


class Aggregator(ABC):
    """How a batch of deltas becomes one pseudo-gradient."""

    name: ClassVar[str]
    uses_history: ClassVar[bool] = False
    """Whether ``__call__`` wants the previous aggregate (the strategy keeps and persists it)."""

    def min_updates(self) -> int:
        """Smallest batch this rule accepts."""
        return 1

    def __call__(
        self,
        deltas: Sequence[Weights],
        num_samples: Sequence[int],
        previous: Weights | None = None,
    ) -> Weights:
        """Aggregate ``deltas`` (raises ``AggregationError`` when the batch does not qualify).

        ``num_samples`` are the updates' sample counts; ``previous`` is the last aggregate (for
        rules with ``uses_history``; None before the first)."""
        return self._aggregate(Batch(deltas, num_samples, previous))

    @abstractmethod
    def _aggregate(self, batch: Batch) -> Weights:
        """The rule itself, on ``batch``."""


def _weighted() -> Any:
    """The ``weighted`` parameter of Mean and GeometricMedian (declared once for both)."""
    return param(
        False,
        help="weight each update by its num_samples (false: uniform, as in the paper); "
        "geomed refuses true (not robust: SECURITY.md)",
    )


def _f() -> Any:
    """The ``f`` parameter of Krum and Bulyan (declared once for both)."""
    return param(1, low=0, help="faulty updates tolerated (krum: n > 2f+2, bulyan: n >= 4f+3)")


@dataclass(frozen=True, kw_only=True)
class Mean(Aggregator):
    """FedAvg's mean of the deltas."""

    name: ClassVar[str] = "mean"
    weighted: bool = _weighted()
    """Weight each delta by its ``num_samples`` (False: uniform, as in the seed paper)."""

    def _aggregate(self, batch: Batch) -> Weights:
        weights = [float(s) for s in batch.num_samples] if self.weighted else None
        return agg.fedavg(batch.deltas, weights)


@dataclass(frozen=True, kw_only=True)
class Median(Aggregator):
    """Coordinate-wise median (tolerates any f < n/2)."""

    name: ClassVar[str] = "median"

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.coordinate_median(batch.deltas)


@dataclass(frozen=True, kw_only=True)
class TrimmedMean(Aggregator):
    """Coordinate-wise beta-trimmed mean (tolerates f <= floor(beta * n))."""

    name: ClassVar[str] = "trimmed_mean"
    beta: float = param(
        0.1,
        low=0.0,
        high=0.5,
        high_open=True,
        help="fraction trimmed from each end of every coordinate",
    )
    """Fraction trimmed from each end, in [0, 0.5)."""

    def __post_init__(self) -> None:
        check_params(self)

    def min_updates(self) -> int:
        return agg.min_trimmed_updates(self.beta)

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.trimmed_mean(batch.deltas, self.beta)


@dataclass(frozen=True, kw_only=True)
class Krum(Aggregator):
    """Krum (m=1) or Multi-Krum (mean of the m best-scored deltas); needs n > 2f + 2."""

    name: ClassVar[str] = "krum"
    f: int = _f()
    """Faulty updates tolerated."""
    m: int | None = param(1, low=1, help="updates multi-krum averages (none: n - f)")
    """Updates averaged; None means n - f (the largest Multi-Krum allows)."""

    def __post_init__(self) -> None:
        check_params(self)

    def min_updates(self) -> int:
        return max(2 * self.f + 3, (self.m or 0) + self.f)

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.krum(batch.deltas, self.f, self.m)


@dataclass(frozen=True, kw_only=True)
class Bulyan(Aggregator):
    """Bulyan over Krum; needs n >= 4f + 3."""

    name: ClassVar[str] = "bulyan"
    f: int = _f()
    """Faulty updates tolerated."""

    def __post_init__(self) -> None:
        check_params(self)

    def min_updates(self) -> int:
        return 4 * self.f + 3

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.bulyan(batch.deltas, self.f)


@dataclass(frozen=True, kw_only=True)
class GeometricMedian(Aggregator):
    """Smoothed geometric median by Weiszfeld iterations (RFA); tolerates f < n/2.

    Uniform only: weighted by ``num_samples`` it would tolerate faulty updates up to half of
    the total *weight*, and a sample count is whatever a robot claims (up to the server's
    ``max_num_samples``), so one robot claiming the cap could be the aggregate. Bounding each
    share instead would make robustness depend on a clip threshold the honest robots' counts
    must not exceed; refusing keeps the rule's guarantee the one it documents."""

    name: ClassVar[str] = "geomed"
    weighted: bool = _weighted()
    """Refused if true (see the class docstring); kept so the refusal can say why."""
    eps: float = param(
        1e-6, name="geomed_eps", low=0.0, low_open=True, help="Weiszfeld smoothing nu"
    )
    """Smoothing nu: distances below it count as it (same units as update L2 norms)."""
    max_iter: int = param(100, name="geomed_iters", low=1, help="Weiszfeld iterations at most")
    """Weiszfeld iterations at most (each is O(n^2) once the Gram matrix is built)."""
    tol: float = 1e-8
    """Stop when the objective improves by less than this fraction (not a server parameter)."""

    def __post_init__(self) -> None:
        check_params(self)
        require(math.isfinite(self.tol) and self.tol >= 0, "tol", "must be >= 0", self.tol)
        require(
            not self.weighted,
            "weighted",
            "must be false for geomed: weighted by the num_samples robots claim, one robot "
            "claiming max_num_samples can outweigh all others and be the aggregate (the "
            "median tolerates faulty updates up to half of the weight, not of the robots); "
            "use geomed unweighted, or mean with weighted=true among trusted robots only",
            self.weighted,
        )

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.geometric_median(
            batch.deltas, eps=self.eps, max_iter=self.max_iter, tol=self.tol
        )


@dataclass(frozen=True, kw_only=True)
class CenteredClip(Aggregator):
    """Centered clipping around the previous aggregate (zero update in the first round)."""

    name: ClassVar[str] = "centered_clip"
    uses_history: ClassVar[bool] = True
    tau: float = param(
        1.0,
        name="clip_tau",
        low=0.0,
        low_open=True,
        help="centered-clipping radius (units of update L2 norm)",
    )
    """Clipping radius, in the units of update L2 norms."""
    iters: int = param(3, name="clip_iters", low=1, help="centered-clipping iterations")
    """Clipping iterations per aggregation (the result moves at most iters * tau)."""

    def __post_init__(self) -> None:
        check_params(self)

    def _aggregate(self, batch: Batch) -> Weights:
        return agg.centered_clip(batch.deltas, self.tau, batch.previous, self.iters)
