"""Operations on model weights (lists of arrays) shared by the aggregators.

Public: ``global_norm``, ``clip_update_norm`` and ``is_finite`` (the server applies the last two
to every update before any strategy sees it).

The batched primitives (``gram_matrix``, ``linear_combination``, ``coordinatewise``) work over
*column blocks*: the same slice of coordinates taken from every update, so memory stays bounded
(a few MB) however large the model, and hot loops run on cache-resident buffers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import cast

import numpy as np
import numpy.typing as npt

from fedserver.strategies.base import AggregationError, Array, Weights
from fedserver.strategies.lazy import LazyTensor

BLOCK_BYTES = 1 << 19
"""Target size of one per-update slice of a column block (fits in L2 with its accumulator)."""

GRAM_BLOCK_BYTES = 1 << 23
"""Target size of one float64 (n x block) stack used to accumulate a Gram matrix."""

SORT_BLOCK_BYTES = 1 << 21
"""Target size of one (n x block) stack sorted by the coordinate-wise rules."""

F64 = npt.NDArray[np.float64]


def global_norm(weights: Weights) -> float:
    """L2 norm over all tensors together: ``sqrt(sum_t ||w_t||^2)``, accumulated in float64."""
    total = 0.0
    for tensor in weights:
        flat = np.asarray(tensor, dtype=np.float64).reshape(-1)
        total += float(np.dot(flat, flat))
    return math.sqrt(total)


def clip_update_norm(delta: Weights, max_norm: float) -> Weights:
    """Scale ``delta`` so its global L2 norm is at most ``max_norm`` (direction unchanged).

    ``delta * min(1, max_norm / ||delta||)``. The input arrays are never modified; when no scaling
    is needed the returned list holds the same array objects (no copy).

    Raises:
        ValueError: ``max_norm`` is not a positive number, or ``delta`` is not finite.
    """
    if not max_norm > 0:  # also rejects NaN
        raise ValueError(f"max_norm must be > 0, got {max_norm}")
    norm = global_norm(delta)
    if not math.isfinite(norm):
        raise ValueError("cannot clip a non-finite update (reject it with is_finite first)")
    if norm <= max_norm:
        return list(delta)
    scale = max_norm / norm
    return [np.multiply(t, scale).astype(t.dtype, copy=False) for t in delta]


def is_finite(weights: Weights) -> bool:
    """True when no tensor holds a NaN or an infinity."""
    return all(bool(np.isfinite(tensor).all()) for tensor in weights)


def check_batch(points: Sequence[Weights]) -> None:
    """Raise ``AggregationError`` for an empty batch or mismatched tensor structure.

    The server validates updates against the global model; this catches direct callers of the
    pure functions passing inconsistent lists.
    """
    if not points:
        raise AggregationError("no updates to aggregate")
    first = points[0]
    for index, point in enumerate(points[1:], start=1):
        if len(point) != len(first):
            raise AggregationError(
                f"update {index} has {len(point)} tensors, update 0 has {len(first)}"
            )
        for t, (a, b) in enumerate(zip(point, first, strict=True)):
            if a.shape != b.shape:
                raise AggregationError(
                    f"update {index} tensor {t} has shape {a.shape}, update 0 has {b.shape}"
                )


def result_dtype(tensor: Array) -> np.dtype[np.floating]:
    """Dtype of an aggregate of ``tensor``s: theirs if floating point, else float64."""
    if np.issubdtype(tensor.dtype, np.floating):
        return np.dtype(tensor.dtype)
    return np.dtype(np.float64)


def _flat(tensor: Array) -> Array:
    """Contiguous 1-D view of a tensor (copies only if it was not contiguous); a
    :class:`~fedserver.strategies.lazy.LazyTensor` stays lazy (its slices are computed when
    read: every reader here takes slices)."""
    if isinstance(tensor, LazyTensor):
        return cast(Array, tensor.flat())
    return np.ascontiguousarray(tensor).reshape(-1)


def _block_len(itemsize: int, rows: int = 1, budget: int = BLOCK_BYTES) -> int:
    return max(1024, budget // (itemsize * rows))


def _accumulator(template: Array) -> tuple[np.dtype[np.floating], np.dtype[np.floating]]:
    """(result dtype, accumulator dtype): sums run in float32 at least, so a float16 model's
    aggregate is rounded once, not at every addition; float32 sums stay float32 (a float64
    accumulator doubles the cost of FedAvg's batch mean, and arrival order no longer changes
    the bits: the strategies order their batch)."""
    dtype = result_dtype(template)
    return dtype, np.promote_types(dtype, np.float32)


def linear_combination(points: Sequence[Weights], coeffs: Sequence[float]) -> Weights:
    """``sum_i coeffs[i] * points[i]`` per tensor, in the points' dtype (summed in float32 at
    least), in the order given.

    Blocked so the accumulator and the scaled temporary stay in cache: each update's block is
    read once, which keeps this within a small factor of a plain in-place sum.
    """
    check_batch(points)
    if len(coeffs) != len(points):
        raise ValueError(f"{len(coeffs)} coefficients for {len(points)} updates")
    scalars = [float(c) for c in coeffs]  # Python floats: no float64 upcast of float32 arrays
    out: Weights = []
    for t, template in enumerate(points[0]):
        dtype, acc_dtype = _accumulator(template)
        flats = [_flat(p[t]) for p in points]
        result = np.empty(template.size, dtype=dtype)
        direct = acc_dtype == dtype
        step = _block_len(acc_dtype.itemsize)
        acc = result if direct else np.empty(min(step, result.size), dtype=acc_dtype)
        tmp = np.empty(min(step, result.size), dtype=acc_dtype)
        for start in range(0, result.size, step):
            size = min(step, result.size - start)
            block = acc[start : start + size] if direct else acc[:size]
            scratch = tmp[:size]
            np.multiply(flats[0][start : start + step], scalars[0], out=block, dtype=acc_dtype)
            for flat, c in zip(flats[1:], scalars[1:], strict=True):
                np.multiply(flat[start : start + step], c, out=scratch, dtype=acc_dtype)
                np.add(block, scratch, out=block)
            if not direct:
                result[start : start + size] = block
        out.append(result.reshape(template.shape))
    return out


def mean(points: Sequence[Weights]) -> Weights:
    """Uniform mean per tensor, by blocked in-place summation (in float32 at least) and
    scaling, in the order given."""
    check_batch(points)
    scale = 1.0 / len(points)
    out: Weights = []
    for t, template in enumerate(points[0]):
        dtype, acc_dtype = _accumulator(template)
        flats = [_flat(p[t]) for p in points]
        result = np.empty(template.size, dtype=dtype)
        direct = acc_dtype == dtype
        step = _block_len(acc_dtype.itemsize)
        acc = result if direct else np.empty(min(step, result.size), dtype=acc_dtype)
        for start in range(0, result.size, step):
            size = min(step, result.size - start)
            block = acc[start : start + size] if direct else acc[:size]
            np.copyto(block, flats[0][start : start + step], casting="same_kind")
            for flat in flats[1:]:
                np.add(block, flat[start : start + step], out=block)
            if not direct:
                np.multiply(block, scale, out=block)
                result[start : start + size] = block
        if direct:
            np.multiply(result, scale, out=result)
        out.append(result.reshape(template.shape))
    return out


def column_blocks(
    points: Sequence[Weights], dtype: npt.DTypeLike | None, budget: int
) -> Iterator[Array]:
    """Yield (n x b) stacks of the same b coordinates from every point, tensor by tensor.

    ``dtype=None`` keeps each tensor's own (floating) dtype. The yielded array is a view into a
    reused buffer: consume it before the next iteration.
    """
    n = len(points)
    for t, template in enumerate(points[0]):
        block_dtype = result_dtype(template) if dtype is None else np.dtype(dtype)
        flats = [_flat(p[t]) for p in points]
        step = _block_len(block_dtype.itemsize, rows=n, budget=budget)
        buffer = np.empty((n, min(step, template.size)), dtype=block_dtype)
        for start in range(0, template.size, step):
            width = min(step, template.size - start)
            block = buffer[:, :width]
            for i, flat in enumerate(flats):
                if isinstance(flat, LazyTensor):
                    flat.read_into(start, block[i])
                else:
                    block[i] = flat[start : start + width]
            yield block


def gram_matrix(points: Sequence[Weights], centre: Weights | None = None) -> F64:
    """``G[i, j] = <x_i - c, x_j - c>`` over all tensors, in float64.

    Every distance the robust aggregators need follows from it (``||x_i - x_j||^2 = G_ii + G_jj -
    2 G_ij``), and so does the distance from any affine combination ``v = sum_j w_j x_j`` (with
    ``sum w = 1``) to each point, in O(n^2) instead of O(n d). Distances do not depend on the
    centre ``c``, but rounding does: an entry's error scales with its size, so ``c`` must lie
    near the points (or combinations) whose distances matter. ``centre=None`` uses the
    coordinate-wise median, which stays among the majority however far a minority of outliers
    lies, and keeps integer inputs exact.
    """
    check_batch(points)
    n = len(points)
    rows = [*points] if centre is None else [*points, centre]
    check_batch(rows)
    gram = np.zeros((n, n), dtype=np.float64)
    for block in column_blocks(rows, None, GRAM_BLOCK_BYTES // 2):
        mid = median_of_sorted(sort_columns(block)) if centre is None else block[n]
        shifted = np.subtract(block[:n], mid, dtype=np.float64)
        gram += shifted @ shifted.T
    result: F64 = (gram + gram.T) * 0.5  # exactly symmetric, so d_ij == d_ji bit for bit
    return result


def pairwise_sq_distances(gram: F64) -> F64:
    """Squared distances from a Gram matrix, clamped at 0 against rounding."""
    diag = np.diag(gram)
    dist: F64 = np.maximum(diag[:, None] + diag[None, :] - 2.0 * gram, 0.0)
    np.fill_diagonal(dist, 0.0)
    return dist


def sq_distances_to_combination(gram: F64, coeffs: F64) -> F64:
    """``||x_i - sum_j coeffs_j x_j||^2`` for every i, given ``sum(coeffs) == 1``."""
    g_w = gram @ coeffs
    result: F64 = np.maximum(np.diag(gram) - 2.0 * g_w + float(coeffs @ g_w), 0.0)
    return result


def sort_columns(stack: Array) -> Array:
    """The columns of an (n x b) stack, each sorted, as the rows of a (b x n) array.

    Transposing first lets numpy's SIMD sort run on contiguous rows: about twice as fast as
    sorting along axis 0. The result is always a copy: ``stack`` is left as it was (an n x 1
    stack's ``.T`` is already contiguous, so ``ascontiguousarray`` would sort the caller's rows).
    """
    rows = np.array(stack.T, order="C")
    rows.sort(axis=1)
    return rows


def median_of_sorted(rows: Array) -> Array:
    """Median of each sorted row (the mean of the middle two, in float64, for even n)."""
    n = rows.shape[1]
    if n % 2:
        return rows[:, n // 2]
    result: Array = (rows[:, n // 2 - 1].astype(np.float64) + rows[:, n // 2]) * 0.5
    return result


def coordinatewise(points: Sequence[Weights], reduce: Callable[[Array], Array]) -> Weights:
    """Apply ``reduce`` (an (n x b) stack -> b values) to every coordinate of the batch.

    Stacks are in the points' own dtype; the result is cast back to it.
    """
    check_batch(points)
    out: Weights = []
    for t, template in enumerate(points[0]):
        dtype = result_dtype(template)
        single = [[p[t]] for p in points]
        flat_out = np.empty(template.size, dtype=dtype)
        start = 0
        for block in column_blocks(single, dtype, SORT_BLOCK_BYTES):
            flat_out[start : start + block.shape[1]] = reduce(block)
            start += block.shape[1]
        out.append(flat_out.reshape(template.shape))
    return out
