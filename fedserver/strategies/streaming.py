"""A running weighted sum of deltas: the mean rule folded one update at a time.

The mean of FedAvg and FedBuff is linear, so the server need not hold a round's updates to
compute it: each accepted update is folded in as it arrives, ``sum += c_i * (w_i - base_i)``
and ``total += t_i``, with ``c_i = t_i * s(staleness_i)`` and ``t_i`` 1 (uniform) or
``num_samples`` (weighted), and the round's pseudo-gradient is ``sum / total``. Memory is one
float64 copy of the model however many robots report, and closing a round costs one pass over
the model instead of one per update.

A term can be added to the mean at close without counting in ``total``
(:meth:`RunningMean.mean`'s ``corrections``): the server scales a delta longer than the
round's norm bound down to the bound by adding ``-(1 - bound / norm) * c_i * delta_i``, as the
bound is only known once the round's norms are.

The sums are float64, so the result agrees with the batch rule (float32 arithmetic in the
updates' dtype) to float32 rounding, and is the more exact of the two.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from fedserver.strategies.base import Weights
from fedserver.strategies.tensors import BLOCK_BYTES

_STEP = BLOCK_BYTES // 8
"""Elements per block (a float64 block of the sum and its float32 temporary stay in cache)."""

Term = tuple[Weights, Weights, float]
"""(client weights, base weights, coefficient): ``coefficient * (weights - base)``."""


class RunningMean:
    """``sum_i c_i * (w_i - base_i)`` and ``sum_i t_i`` over the updates folded in so far."""

    def __init__(self, template: Weights) -> None:
        self._shapes = [t.shape for t in template]
        self._dtypes = [t.dtype for t in template]
        self._ends = np.cumsum([t.size for t in template]).tolist()
        self._sum = np.zeros(self._ends[-1] if self._ends else 0, dtype=np.float64)
        self.total = 0.0
        """Sum of the folded updates' normalising weights ``t_i``."""
        self.ids: set[str] = set()
        """Ids of the updates folded in."""

    def fold(
        self, update_id: str, weights: Weights, base: Weights, coeff: float, weight: float
    ) -> None:
        """Add ``coeff * (weights - base)`` to the sum and ``weight`` to the total.

        ``weights`` and ``base`` are the model's tensors, or each the whole model as one flat
        array (in the template's order): the same sum, in fewer numpy calls."""
        if update_id in self.ids:
            raise ValueError(f"update {update_id!r} is already folded in")
        _accumulate(self._targets(self._sum, weights), weights, base, coeff)
        self.total += weight
        self.ids.add(update_id)

    def fold_delta(self, update_id: str, delta: np.ndarray, coeff: float, weight: float) -> None:
        """:meth:`fold` of an update whose ``weights - base`` is ``delta``, the whole model as
        one flat float64 array (in the template's order); ``delta`` is scaled in place."""
        if update_id in self.ids:
            raise ValueError(f"update {update_id!r} is already folded in")
        if delta.shape != self._sum.shape or delta.dtype != np.float64:
            raise ValueError(
                f"a delta of {delta.shape} {delta.dtype} for a sum of {self._sum.size}"
            )
        delta *= coeff
        self._sum += delta
        self.total += weight
        self.ids.add(update_id)

    def mean(self, corrections: Iterable[Term] = ()) -> Weights:
        """``(sum + corrections) / total`` in the model's dtypes (the running sum itself is left
        as it was, so a failed aggregation can be tried again)."""
        if self.total <= 0:
            raise ValueError("nothing folded in (or every weight is zero): no mean")
        total = self._sum.copy()
        for weights, base, coeff in corrections:
            _accumulate(self._targets(total, weights), weights, base, coeff)
        total /= self.total
        return [
            s.astype(dtype).reshape(shape)
            for s, shape, dtype in zip(self._split(total), self._shapes, self._dtypes, strict=True)
        ]

    def _split(self, flat: np.ndarray) -> list[np.ndarray]:
        """Views of ``flat``, one per tensor of the template."""
        return np.split(flat, self._ends[:-1])

    def _targets(self, flat: np.ndarray, weights: Weights) -> list[np.ndarray]:
        if len(weights) == 1 and len(self._ends) > 1 and weights[0].size == flat.size:
            return [flat]  # a flat update
        return self._split(flat)


def _accumulate(sums: list[np.ndarray], weights: Weights, base: Weights, coeff: float) -> None:
    """``sums += coeff * (weights - base)`` block by block (no model-sized temporary).

    The blocks' float64 difference goes to one scratch buffer, and a coefficient of 1 (FedAvg
    of a synchronous round, uniform weights) multiplies nothing: the same sums, ~25% less time
    for a large model."""
    scratch = np.empty(min(_STEP, max((a.size for a in sums), default=0)), dtype=np.float64)
    for acc, w, b in zip(sums, weights, base, strict=True):
        fw, fb = w.reshape(-1), b.reshape(-1)
        if fw.size != acc.size or fb.size != acc.size:
            raise ValueError(f"tensor of {fw.size} elements folded into one of {acc.size}")
        for i in range(0, acc.size, _STEP):
            part = acc[i : i + _STEP]
            d = scratch[: part.size]
            np.subtract(fw[i : i + _STEP], fb[i : i + _STEP], out=d, dtype=np.float64)
            if coeff != 1.0:
                d *= coeff
            np.add(part, d, out=part)
