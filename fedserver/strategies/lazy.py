"""Tensors computed a slice at a time when read: a batch rule's deltas within a memory budget.

A batch rule (median, trimmed mean, Krum, Bulyan, geometric median, centered clipping) needs
every update of its batch at once, and the server gave it each update's delta
``weights - base`` as a new array: with the updates read back from their files too, a round's
close held about 2 x n x model bytes (8 GB for 1,000 robots x 4 MB). The rules only read their
deltas a column block at a time, though (``tensors.column_blocks``, ``mean``,
``linear_combination``), so the server hands them :class:`LazyTensor` s instead: each block of
each delta is computed when a rule reads it, from the update's weights (mapped from its file:
page cache the kernel can take back, not process memory) and the base model. The close then
holds blocks, not deltas.

Every element goes through the same numpy operations, in the same dtype, as the whole-array
expression it replaces (``w - b``, then each scale), so a slice is bit for bit the same slice of
that expression. Any other reader gets the whole tensor from ``np.asarray``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from fedserver.strategies.base import Array

Part = Callable[[int, int, Array | None], Array]
"""``part(start, stop, out)``: elements ``start:stop`` of the tensor's flat form, written into
``out`` (of the tensor's dtype and that size) and returned, or into a new array if None."""


class LazyTensor:
    """A tensor of ``shape`` and ``dtype`` whose elements ``part`` computes on demand.

    Slicing its flat form (:meth:`flat`, then ``[start:stop]``) computes just those elements;
    ``np.asarray`` (and any numpy function given it) computes it whole.
    """

    __slots__ = ("_part", "dtype", "ndim", "shape", "size")

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype[Any], part: Part) -> None:
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.ndim = len(self.shape)
        self.size = int(np.prod(self.shape, dtype=np.int64))
        self._part = part

    def __repr__(self) -> str:
        return f"LazyTensor(shape={self.shape}, dtype={self.dtype})"

    def flat(self) -> LazyTensor:
        """The same elements as a 1-D tensor (computes nothing)."""
        return self if self.ndim == 1 else LazyTensor((self.size,), self.dtype, self._part)

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("len() of a 0-d tensor")
        return self.shape[0]

    def __getitem__(self, key: Any) -> Array:
        if self.ndim == 1 and isinstance(key, slice) and key.step in (None, 1):
            start, stop, _ = key.indices(self.size)
            return self._part(start, max(start, stop), None)
        whole: Array = np.asarray(self)[key]
        return whole

    def read_into(self, start: int, out: Array) -> None:
        """``out[...] = flat()[start:start + out.size]``, computed in ``out`` itself if it is
        of this dtype (no temporary: what ``column_blocks`` does for each row of a block)."""
        if out.dtype == self.dtype and out.ndim == 1:
            self._part(start, start + out.size, out)
        else:
            out[...] = self._part(start, start + out.size, None)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> Array:
        whole = self._part(0, self.size, None).reshape(self.shape)
        return whole if dtype is None else whole.astype(dtype, copy=False)

    def times(self, factor: float | Array) -> LazyTensor:
        """``self * factor`` in this dtype (a Python float or a 0-d array of this dtype)."""
        part = self._part

        def scaled(start: int, stop: int, out: Array | None) -> Array:
            result = part(start, stop, out)
            np.multiply(result, factor, out=result)
            return result

        return LazyTensor(self.shape, self.dtype, scaled)


def lazy_delta(weights: Array, base: Array) -> LazyTensor:
    """``weights - base``, elements computed when read (both are read, never copied)."""
    w, b = weights.reshape(-1), base.reshape(-1)
    if w.size != b.size:
        raise ValueError(f"a tensor of {w.size} elements minus one of {b.size}")

    def part(start: int, stop: int, out: Array | None) -> Array:
        return np.subtract(w[start:stop], b[start:stop], out=out)

    return LazyTensor(weights.shape, np.result_type(weights, base), part)


def lazy_sum(base: Array, delta: LazyTensor) -> LazyTensor:
    """``(base + delta).astype(base.dtype)``, elements computed when read."""
    b = base.reshape(-1)
    flat = delta.flat()

    def part(start: int, stop: int, out: Array | None) -> Array:
        result = np.add(b[start:stop], flat[start:stop]).astype(base.dtype, copy=False)
        if out is None:
            return result
        out[...] = result
        return out

    return LazyTensor(base.shape, base.dtype, part)


def as_arrays(tensors: Sequence[LazyTensor]) -> list[Array]:
    """``tensors`` typed as the arrays they stand in for (the rules' readers slice them,
    ``fedserver.strategies.tensors._flat``; anything else converts them whole)."""
    return [cast(Array, t) for t in tensors]
