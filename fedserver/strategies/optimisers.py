"""Server optimisers: how an aggregated pseudo-gradient moves the global model.

The pseudo-gradient ``g`` is an aggregate of client deltas (client minus global), so it already
points downhill: every optimiser *adds* its step. Each optimiser is a frozen configuration with a
pure ``step(weights, g, state) -> (new_weights, new_state)``; the strategy owns the state and
persists it (``OptState`` maps ``"<slot>.<tensor index>"`` to an array, e.g. ``"m.0"``).

Formulas (Reddi et al. 2021, "Adaptive Federated Optimization", Algorithm 2; Hsu et al. 2019 for
FedAvgM), with ``eta`` the server learning rate, starting from ``m = 0`` and ``v = tau^2``:

* SGD:      ``w += eta * g``  (``eta = 1``: plain FedAvg)
* AvgM:     ``m = momentum * m + g``;  ``w += eta * m``
* Adam:     ``m = b1 m + (1 - b1) g``;  ``v = b2 v + (1 - b2) g^2``;
            ``w += eta m / (sqrt(v) + tau)``
* Yogi:     as Adam but ``v = v - (1 - b2) g^2 sign(v - g^2)``
* Adagrad:  as Adam but ``v = v + g^2``

The adaptive rules have no bias correction, as in the paper.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from fedserver.strategies.base import AggregationError, Array, Weights
from fedserver.strategies.params import check_params, param
from fedserver.strategies.tensors import result_dtype

OptState = dict[str, Array]


def _lr(default: float) -> Any:
    """The server learning rate of every optimiser (declared once; defaults differ)."""
    return param(default, name="server_lr", low=0.0, low_open=True, help="server learning rate eta")


def _decay(default: float, help: str) -> Any:
    """A decay rate in [0, 1): momentum, beta1, beta2."""
    return param(default, low=0.0, high=1.0, high_open=True, help=help)


def _beta1(default: float) -> Any:
    return _decay(default, "first-moment decay")


def _beta2() -> Any:
    return _decay(0.99, "second-moment decay")


class ServerOptimiser(ABC):
    """Applies a pseudo-gradient to the global weights."""

    name: ClassVar[str]
    slots: ClassVar[tuple[str, ...]] = ()
    """Per-tensor state arrays this optimiser keeps (e.g. ``("m", "v")``)."""
    lr: float

    @abstractmethod
    def step(
        self, weights: Weights, pseudo_grad: Weights, state: Mapping[str, Array]
    ) -> tuple[Weights, OptState]:
        """Return new weights and new state; neither input is modified."""

    def validate_state(self, state: Mapping[str, Array]) -> None:
        """Raise ``ValueError`` unless ``state`` has exactly this optimiser's keys (or is empty)."""
        if not state:
            return
        count = sum(1 for key in state if key.startswith(f"{self.slots[0]}.")) if self.slots else 0
        expected = {f"{slot}.{i}" for slot in self.slots for i in range(count)}
        if set(state) != expected:
            raise ValueError(
                f"server optimiser {self.name!r} expects state keys "
                f"{sorted(expected) or '(none)'}, got {sorted(state)}"
            )

    def _slot(
        self, state: Mapping[str, Array], slot: str, grads: Weights, fill: float
    ) -> list[Array]:
        """The ``slot`` arrays for every tensor, initialised to ``fill`` when state is empty: at
        least float32, so a float16 model's second moment does not round ``g**2`` away."""
        if not state:
            return [
                np.full(g.shape, fill, dtype=np.promote_types(result_dtype(g), np.float32))
                for g in grads
            ]
        arrays = [state[f"{slot}.{i}"] for i in range(len(grads))]
        for i, (a, g) in enumerate(zip(arrays, grads, strict=True)):
            if a.shape != g.shape:
                raise AggregationError(
                    f"server optimiser state {slot}.{i} has shape {a.shape}, model tensor {i} "
                    f"has {g.shape}: the state belongs to a different model"
                )
        return arrays


def _apply(weights: Weights, steps: list[Array]) -> Weights:
    return [np.add(w, s).astype(w.dtype, copy=False) for w, s in zip(weights, steps, strict=True)]


@dataclass(frozen=True, kw_only=True)
class SGD(ServerOptimiser):
    """``w += lr * g`` (lr = 1: FedAvg)."""

    name: ClassVar[str] = "sgd"
    lr: float = _lr(1.0)
    """Server learning rate eta."""

    def __post_init__(self) -> None:
        check_params(self)

    def step(
        self, weights: Weights, pseudo_grad: Weights, state: Mapping[str, Array]
    ) -> tuple[Weights, OptState]:
        if self.lr == 1.0:
            return _apply(weights, list(pseudo_grad)), {}
        return _apply(weights, [np.multiply(g, self.lr) for g in pseudo_grad]), {}


@dataclass(frozen=True, kw_only=True)
class AvgM(ServerOptimiser):
    """FedAvgM: server momentum ``m = momentum * m + g``, ``w += lr * m``."""

    name: ClassVar[str] = "avgm"
    slots: ClassVar[tuple[str, ...]] = ("m",)
    lr: float = _lr(1.0)
    """Server learning rate eta."""
    momentum: float = _decay(0.9, "FedAvgM server momentum")
    """Momentum beta, in [0, 1)."""

    def __post_init__(self) -> None:
        check_params(self)

    def step(
        self, weights: Weights, pseudo_grad: Weights, state: Mapping[str, Array]
    ) -> tuple[Weights, OptState]:
        old = self._slot(state, "m", pseudo_grad, 0.0)
        m: list[Array] = [self.momentum * a + g for a, g in zip(old, pseudo_grad, strict=True)]
        new_state = {f"m.{i}": a for i, a in enumerate(m)}
        return _apply(weights, [self.lr * a for a in m]), new_state


@dataclass(frozen=True, kw_only=True)
class _Adaptive(ServerOptimiser):
    """Shared first moment and update of FedAdam / FedYogi / FedAdagrad."""

    slots: ClassVar[tuple[str, ...]] = ("m", "v")
    lr: float = _lr(0.01)
    """Server learning rate eta."""
    beta1: float = _beta1(0.9)
    """First-moment decay, in [0, 1)."""
    tau: float = param(1e-3, low=0.0, low_open=True, help="adaptivity floor")
    """Adaptivity floor: added to sqrt(v); v starts at tau^2."""

    def __post_init__(self) -> None:
        check_params(self)

    @abstractmethod
    def _second_moment(self, v: Array, g_sq: Array) -> Array:
        """The new v from the old one and ``g**2``."""

    def step(
        self, weights: Weights, pseudo_grad: Weights, state: Mapping[str, Array]
    ) -> tuple[Weights, OptState]:
        old_m = self._slot(state, "m", pseudo_grad, 0.0)
        old_v = self._slot(state, "v", pseudo_grad, self.tau**2)
        m = [
            self.beta1 * a + (1.0 - self.beta1) * g for a, g in zip(old_m, pseudo_grad, strict=True)
        ]
        v = [
            self._second_moment(a, np.square(g, dtype=a.dtype))
            for a, g in zip(old_v, pseudo_grad, strict=True)
        ]
        steps: list[Array] = [
            self.lr * a / (np.sqrt(b) + self.tau) for a, b in zip(m, v, strict=True)
        ]
        new_state = {f"m.{i}": a for i, a in enumerate(m)} | {f"v.{i}": b for i, b in enumerate(v)}
        return _apply(weights, steps), new_state


@dataclass(frozen=True, kw_only=True)
class Adam(_Adaptive):
    """FedAdam: ``v = beta2 v + (1 - beta2) g^2``."""

    name: ClassVar[str] = "adam"
    beta2: float = _beta2()
    """Second-moment decay, in [0, 1)."""

    def _second_moment(self, v: Array, g_sq: Array) -> Array:
        result: Array = self.beta2 * v + (1.0 - self.beta2) * g_sq
        return result


@dataclass(frozen=True, kw_only=True)
class Yogi(_Adaptive):
    """FedYogi: ``v = v - (1 - beta2) g^2 sign(v - g^2)`` (v grows or shrinks additively)."""

    name: ClassVar[str] = "yogi"
    beta2: float = _beta2()
    """Second-moment rate, in [0, 1)."""

    def _second_moment(self, v: Array, g_sq: Array) -> Array:
        result: Array = v - (1.0 - self.beta2) * g_sq * np.sign(v - g_sq)
        return result


@dataclass(frozen=True, kw_only=True)
class Adagrad(_Adaptive):
    """FedAdagrad: ``v = v + g^2`` (beta1 = 0 by default: no server momentum)."""

    name: ClassVar[str] = "adagrad"
    beta1: float = _beta1(0.0)
    """First-moment decay, in [0, 1) (0: plain Adagrad)."""

    def _second_moment(self, v: Array, g_sq: Array) -> Array:
        result: Array = v + g_sq
        return result
