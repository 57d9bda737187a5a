"""Staleness functions ``s(t)``: how much an update ``t`` global versions behind still counts.

All equal 1 at ``t = 0`` and never increase with ``t`` (Xie et al. 2019, "Asynchronous Federated
Optimization", section 5.2):

* constant:   ``s(t) = 1``
* polynomial: ``s(t) = (1 + t)^(-a)``  (``a = 0.5`` gives FedBuff's ``1 / sqrt(1 + t)``)
* hinge:      ``s(t) = 1`` if ``t <= b`` else ``1 / (a (t - b) + 1)``
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from fedserver.strategies.params import check_params, param


def _check_staleness(staleness: int) -> None:
    if staleness < 0:
        raise ValueError(f"staleness must be >= 0, got {staleness}")


def constant_staleness(staleness: int) -> float:
    """``1`` for every staleness (no down-weighting)."""
    _check_staleness(staleness)
    return 1.0


def polynomial_staleness(staleness: int, a: float) -> float:
    """``(1 + staleness) ** -a``."""
    _check_staleness(staleness)
    return float((1.0 + staleness) ** -a)


def hinge_staleness(staleness: int, a: float, b: int) -> float:
    """``1`` up to ``b`` versions behind, then ``1 / (a * (staleness - b) + 1)``."""
    _check_staleness(staleness)
    if staleness <= b:
        return 1.0
    return 1.0 / (a * (staleness - b) + 1.0)


def _a(default: float) -> Any:
    """The ``a`` of the polynomial and hinge functions (declared once; defaults differ)."""
    return param(default, low=0.0, low_open=True, help="staleness decay: (1+t)^-a, or hinge slope")


class StalenessFunction(ABC):
    """A configured ``s(t)``."""

    name: ClassVar[str]

    @abstractmethod
    def __call__(self, staleness: int) -> float:
        """The weight factor for an update ``staleness`` versions behind."""


@dataclass(frozen=True, kw_only=True)
class ConstantStaleness(StalenessFunction):
    """``s(t) = 1``."""

    name: ClassVar[str] = "constant"

    def __call__(self, staleness: int) -> float:
        return constant_staleness(staleness)


@dataclass(frozen=True, kw_only=True)
class PolynomialStaleness(StalenessFunction):
    """``s(t) = (1 + t)^(-a)``."""

    name: ClassVar[str] = "polynomial"
    a: float = _a(0.5)
    """Decay exponent, > 0."""

    def __post_init__(self) -> None:
        check_params(self)

    def __call__(self, staleness: int) -> float:
        return polynomial_staleness(staleness, self.a)


@dataclass(frozen=True, kw_only=True)
class HingeStaleness(StalenessFunction):
    """``s(t) = 1`` for ``t <= b``, else ``1 / (a (t - b) + 1)``."""

    name: ClassVar[str] = "hinge"
    a: float = _a(10.0)
    """Decay slope after the hinge, > 0."""
    b: int = param(4, low=0, help="hinge: versions tolerated at full weight")
    """Versions of staleness tolerated at full weight, >= 0."""

    def __post_init__(self) -> None:
        check_params(self)

    def __call__(self, staleness: int) -> float:
        return hinge_staleness(staleness, self.a, self.b)
