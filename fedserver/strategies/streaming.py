"""A running weighted sum of deltas: the mean rule folded one update at a time.

The mean of FedAvg and FedBuff is linear, so the server need not hold a round's updates to
compute it: each accepted update is folded in as it arrives, and the round's pseudo-gradient
is ``sum_i c_i * (w_i - base_i) / sum_i t_i``, with ``c_i = t_i * s(staleness_i)`` and ``t_i``
1 (uniform) or ``num_samples`` (weighted). Memory is one float64 copy of the model however
many robots report, and closing a round costs one pass over the model per distinct base
instead of one per update.

An update is folded as ``sum += c_i * w_i``, and ``C_b = sum of c_i`` is kept per base: the
``C_b * base`` terms are taken off once, at :meth:`RunningMean.mean`. That reads the update
alone, once, where ``c_i * (w_i - base_i)`` read the base too and cast both: ~40% less time
per fold of a large model. It is as exact: a float32 weight is exact in float64, so a sum of
float32 weights of one coordinate with integer coefficients (uniform or sample weights) is
exact unless they span more than ~29 binary orders of magnitude, and so is ``C_b * base``; the
difference is then the exact sum of the deltas, as ``sum_i (w_i - base_i)`` in float64 was.
With other coefficients (FedBuff's staleness discount) each product rounds at 2**-53 of the
weight, far below the float32 rounding of the result.

A term can be added to the mean at close without counting in ``total``
(:meth:`RunningMean.mean`'s ``corrections``): the server scales a delta longer than the
round's norm bound down to the bound by adding ``-(1 - bound / norm) * c_i * delta_i``, as the
bound is only known once the round's norms are.

The sums are float64, so the result agrees with the batch rule (float32 arithmetic in the
updates' dtype) to float32 rounding, and is the more exact of the two.
"""

from __future__ import annotations

import itertools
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
        self._bases: dict[tuple[int, ...], tuple[Weights, float]] = {}
        """Each base that :meth:`fold` met (by the identity of its arrays, which it holds), with
        the sum of its updates' coefficients: ``coefficient sum * base`` is what :meth:`mean`
        takes off the sum."""

    def fold(
        self, update_id: str, weights: Weights, base: Weights, coeff: float, weight: float
    ) -> None:
        """Add ``coeff * (weights - base)`` to the sum and ``weight`` to the total.

        ``weights`` and ``base`` are the model's tensors, or each the whole model as one flat
        array (in the template's order): the same sum, in fewer numpy calls. ``base`` is held,
        not copied, until :meth:`mean` takes it off: it must not change in between."""
        if update_id in self.ids:
            raise ValueError(f"update {update_id!r} is already folded in")
        sums = self._targets(self._sum, weights)
        _check_sizes(sums, weights)
        _check_sizes(self._targets(self._sum, base), base)
        _add_scaled(sums, weights, coeff)
        key = tuple(id(b) for b in base)
        held, coeffs = self._bases.get(key, (base, 0.0))
        self._bases[key] = (held, coeffs + coeff)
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
        terms = iter(corrections)
        first = next(terms, None)
        if first is None:
            return self._mean_by_blocks()
        total = self._sum.copy()
        for base, coeffs in self._bases.values():
            _add_scaled(self._targets(total, base), base, -coeffs)
        for weights, base, coeff in itertools.chain((first,), terms):
            _accumulate(self._targets(total, weights), weights, base, coeff)
        total /= self.total
        return [
            s.astype(dtype).reshape(shape)
            for s, shape, dtype in zip(self._split(total), self._shapes, self._dtypes, strict=True)
        ]

    def _mean_by_blocks(self) -> Weights:
        """:meth:`mean` with no corrections, one cache-sized block at a time: the same values
        bit for bit (the same operations on each element), without the float64 copy of the
        whole sum and the passes over it (~42 -> ~30 ms for 10M parameters here)."""
        out = [
            np.empty(shape, dtype) for shape, dtype in zip(self._shapes, self._dtypes, strict=True)
        ]
        bases = [(self._per_tensor(base), coeffs) for base, coeffs in self._bases.values()]
        d = np.empty(min(_STEP, max((o.size for o in out), default=0)), dtype=np.float64)
        scaled = np.empty_like(d)
        for t, (o, part) in enumerate(zip(out, self._split(self._sum), strict=True)):
            flat = o.reshape(-1)
            for i in range(0, flat.size, _STEP):
                j = min(i + _STEP, flat.size)
                block = d[: j - i]
                source = part[i:j]  # (the first term reads the sum; the next ones, the block)
                for tensors, coeffs in bases:
                    b = tensors[t][i:j]
                    if coeffs == 1.0:
                        np.subtract(source, b, out=block)
                    else:  # (as _add_scaled's ``sum + (-coeffs) * base``: the same rounding)
                        term = scaled[: j - i]
                        term[...] = b
                        term *= -coeffs
                        np.add(source, term, out=block)
                    source = block
                # (the float64 quotient, rounded once to the model's dtype, as astype does)
                np.divide(source, self.total, out=flat[i:j], casting="same_kind")
        return out

    def _per_tensor(self, arrays: Weights) -> list[np.ndarray]:
        """Flat views of ``arrays`` (the model's tensors, or the whole model as one flat
        array), one per tensor of the template."""
        if len(arrays) == 1 and len(self._ends) > 1:
            return self._split(arrays[0].reshape(-1))
        return [a.reshape(-1) for a in arrays]

    def _split(self, flat: np.ndarray) -> list[np.ndarray]:
        """Views of ``flat``, one per tensor of the template."""
        return np.split(flat, self._ends[:-1])

    def _targets(self, flat: np.ndarray, weights: Weights) -> list[np.ndarray]:
        if len(weights) == 1 and len(self._ends) > 1 and weights[0].size == flat.size:
            return [flat]  # a flat update
        return self._split(flat)


def _check_sizes(sums: list[np.ndarray], arrays: Weights) -> None:
    """Refuse, before anything is added, arrays that do not match the sums they go into."""
    for acc, a in zip(sums, arrays, strict=False):
        if a.size != acc.size:
            raise ValueError(f"tensor of {a.size} elements folded into one of {acc.size}")
    if len(arrays) != len(sums):
        raise ValueError(f"{len(arrays)} tensor(s) folded into a sum of {len(sums)}")


def _add_scaled(sums: list[np.ndarray], arrays: Weights, coeff: float) -> None:
    """``sums += coeff * arrays`` block by block, in float64 (no model-sized temporary); a
    coefficient of 1 or -1 is a plain add or subtract (numpy casts each block as it goes)."""
    scratch = np.empty(min(_STEP, max((a.size for a in sums), default=0)), dtype=np.float64)
    for acc, a in zip(sums, arrays, strict=True):
        fa = a.reshape(-1)
        for i in range(0, acc.size, _STEP):
            part = acc[i : i + _STEP]
            if coeff == 1.0:
                np.add(part, fa[i : i + _STEP], out=part)
            elif coeff == -1.0:
                np.subtract(part, fa[i : i + _STEP], out=part)
            else:
                d = scratch[: part.size]
                d[...] = fa[i : i + _STEP]
                d *= coeff
                np.add(part, d, out=part)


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
