"""Aggregation rules as pure functions: a batch of client deltas in, one pseudo-gradient out.

Every function takes ``deltas`` as a sequence of ``Weights`` (one list of arrays per client, all
with the same tensor shapes), never modifies them, and returns new arrays in the deltas' dtype.
Preconditions that depend on the batch (its size against ``f``, zero total weight) raise
``AggregationError`` with the numbers involved; invalid parameters (negative ``f``, ``beta``
outside ``[0, 0.5)``) raise ``ValueError``. References are in the package docstring.

The rules, with ``x_i`` delta i, ``n`` the batch size and ``f`` the number of faulty (Byzantine)
updates a rule tolerates:

* ``fedavg(deltas, weights=None)``: ``g = sum_i p_i x_i`` with ``p_i = 1/n`` (McMahan et al. 2017,
  the seed paper's rule) or ``p_i = w_i / sum w`` (e.g. ``w_i = num_samples``). Blocked
  accumulation (a cache-sized block at a time) in the deltas' dtype, float32 at least (a
  float16 model's mean is rounded once), keeps it, for 100 x 1M float32, within 2x of a bare
  ``acc += x_i`` loop (``bench/bench_strategies.py``). The server streams the plain mean
  instead (in float64).
* ``coordinate_median(deltas)``: per coordinate, the median; the mean of the two middle values for
  even n. Any ``f < n/2`` faulty values leave every coordinate within the honest values' range
  (Yin et al. 2018).
* ``trimmed_mean(deltas, beta)``: per coordinate, sort, drop ``k = floor(beta n)`` from each end,
  average the other ``n - 2k``. ``0 <= beta < 0.5`` (so ``2k < n``); with ``beta > 0`` the batch
  must be large enough that ``k >= 1``. Tolerates ``f <= k``, with the same range guarantee
  (Yin et al. 2018).
* ``krum(deltas, f, m=1)``: score(i) = sum of squared distances from ``x_i`` to its ``n - f - 2``
  nearest other deltas; Krum returns the best-scored delta, Multi-Krum (``m > 1``; ``None`` means
  ``n - f``) the mean of the ``m`` best. Needs ``n > 2f + 2`` and ``m <= n - f`` (Blanchard et al.
  2017). ``krum_select`` returns the chosen indices.
* ``bulyan(deltas, f)``: select ``theta = n - 2f`` deltas by repeated Krum, then per coordinate
  average the ``theta - 2f`` selected values nearest their median. Needs ``n >= 4f + 3``
  (El Mhamdi et al. 2018). ``bulyan_select`` returns the selection.
* ``geometric_median(deltas, weights=None, eps, max_iter, tol)``: RFA's smoothed geometric median
  ``argmin_v sum_i a_i max(eps, ||v - x_i||)`` by Weiszfeld iterations
  ``v <- sum_i b_i x_i / sum_i b_i``, ``b_i = a_i / max(eps, ||v - x_i||)`` (Pillutla et al. 2022).
  Breakdown point 1/2: with h honest and ``n - h < h`` faulty deltas, ``||v - z|| <= 2 h r /
  (2h - n)`` for ``r`` the honest deltas' largest distance from any point ``z``. With weights
  it is half of the total *weight*, so the strategies use it unweighted (``GeometricMedian``).
* ``centered_clip(deltas, tau, center=None, iters=3)``: ``v <- v + (1/n) sum_i clip_tau(x_i - v)``
  with ``clip_tau(z) = z min(1, tau/||z||)``, from ``v = center`` (Karimireddy et al. 2021); the
  strategies use the previous aggregate as center. ``||v - center|| <= iters * tau`` always.

Krum, Bulyan, geometric median and centered clipping get every distance from one float64 Gram
matrix of the batch (``||x_i - x_j||^2 = G_ii + G_jj - 2 G_ij``, centred on the coordinate median
to keep rounding small next to far outliers), so iterations cost O(n^2), not O(n d). Building it
is a BLAS ``syrk`` per column block: on a host whose cores are busy, run the server with
``OPENBLAS_NUM_THREADS=1`` (worker threads that wait for a core made it 5-15x slower in our
benchmark). Krum-family selections break exact score ties (exact up to the Gram matrix's
rounding) by the total squared distance to all other updates, then by batch order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fedserver.strategies.base import AggregationError, Array, Weights
from fedserver.strategies.tensors import (
    F64,
    check_batch,
    coordinatewise,
    gram_matrix,
    linear_combination,
    mean,
    median_of_sorted,
    pairwise_sq_distances,
    sort_columns,
    sq_distances_to_combination,
)


def normalise_weights(weights: Sequence[float], n: int) -> list[float]:
    """Non-negative weights scaled to sum to 1.

    Raises:
        ValueError: wrong length, or a negative / non-finite weight.
        AggregationError: every weight is zero (for example all ``num_samples`` are 0).
    """
    if len(weights) != n:
        raise ValueError(f"{len(weights)} weights for {n} updates")
    values = [float(w) for w in weights]
    if any(not math.isfinite(w) or w < 0 for w in values):
        raise ValueError(f"weights must be finite and >= 0, got {values}")
    total = math.fsum(values)
    if total <= 0:
        raise AggregationError(f"weights of all {n} updates are zero; nothing to average")
    return [w / total for w in values]


def fedavg(deltas: Sequence[Weights], weights: Sequence[float] | None = None) -> Weights:
    """Mean of the deltas, uniform (``weights=None``) or weighted (e.g. by ``num_samples``)."""
    check_batch(deltas)
    if weights is None:
        return mean(deltas)
    return linear_combination(deltas, normalise_weights(weights, len(deltas)))


def coordinate_median(deltas: Sequence[Weights]) -> Weights:
    """Coordinate-wise median; for an even count, the mean of the two middle values."""
    return coordinatewise(deltas, lambda stack: median_of_sorted(sort_columns(stack)))


def trim_count(n: int, beta: float) -> int:
    """Values dropped from *each* end by ``trimmed_mean``: ``floor(beta * n)``.

    A 1e-9 guard keeps products such as ``0.3 * 10`` (2.9999999999999996 in binary) at 3.
    """
    return math.floor(beta * n + 1e-9)


def min_trimmed_updates(beta: float) -> int:
    """Smallest batch in which ``trimmed_mean(beta)`` trims at least one value per side."""
    _check_beta(beta)
    if beta == 0:
        return 1
    n = max(1, math.ceil(1 / beta) - 1)
    while trim_count(n, beta) == 0:
        n += 1
    return n


def _check_beta(beta: float) -> None:
    if not 0.0 <= beta < 0.5:
        raise ValueError(f"beta must be in [0, 0.5), got {beta}")


def trimmed_mean(deltas: Sequence[Weights], beta: float) -> Weights:
    """Coordinate-wise mean after dropping the ``floor(beta * n)`` smallest and largest values.

    ``beta < 0.5`` guarantees ``2 * floor(beta * n) < n``. With ``beta > 0`` and a batch so small
    that nothing would be trimmed, the rule would silently become the plain mean, so that raises
    ``AggregationError`` instead.
    """
    _check_beta(beta)
    check_batch(deltas)
    n = len(deltas)
    k = trim_count(n, beta)
    if beta > 0 and k == 0:
        raise AggregationError(
            f"trimmed_mean(beta={beta}) trims floor({beta} * {n}) = 0 values per side of {n} "
            f"updates, so it would not be robust; it needs at least {min_trimmed_updates(beta)}"
        )

    def reduce(stack: Array) -> Array:
        if k == 0:
            result: Array = stack.mean(axis=0, dtype=np.float64)
        else:
            result = sort_columns(stack)[:, k : n - k].mean(axis=1, dtype=np.float64)
        return result

    return coordinatewise(deltas, reduce)


def _check_f(f: int) -> None:
    if f < 0:
        raise ValueError(f"f (number of faulty updates) must be >= 0, got {f}")


def _krum_order(dist: F64, f: int) -> list[int]:
    """Indices ordered by Krum score, best first.

    A point's score is the sum of squared distances to its ``r - f - 2`` nearest others (r points;
    at least 1 neighbour, as Bulyan's last rounds have fewer than ``2f + 3`` points left). Ties
    go to the point closer to all others in total, then to the earlier point.
    """
    r = dist.shape[0]
    if r == 1:
        return [0]
    k = min(max(r - f - 2, 1), r - 1)
    others = dist + np.diag(np.full(r, np.inf))
    scores = np.partition(others, k - 1, axis=1)[:, :k].sum(axis=1)
    totals = dist.sum(axis=1)
    order = np.lexsort((np.arange(r), totals, scores))
    return [int(i) for i in order]


def krum_select(deltas: Sequence[Weights], f: int, m: int | None = 1) -> list[int]:
    """Indices of the ``m`` updates Multi-Krum keeps (``m=1``: Krum; ``None``: ``n - f``).

    Preconditions: ``n > 2f + 2`` and ``1 <= m <= n - f``.
    """
    _check_f(f)
    if m is not None and m < 1:
        raise ValueError(f"m (updates selected) must be >= 1, got {m}")
    check_batch(deltas)
    n = len(deltas)
    if n <= 2 * f + 2:
        raise AggregationError(f"krum with f={f} needs n > 2f + 2 = {2 * f + 2} updates, got {n}")
    selected = n - f if m is None else m
    if selected > n - f:
        raise AggregationError(f"multi-krum with f={f} selects at most n - f = {n - f}, m={m}")
    return _krum_order(pairwise_sq_distances(gram_matrix(deltas)), f)[:selected]


def krum(deltas: Sequence[Weights], f: int, m: int | None = 1) -> Weights:
    """Krum (``m=1``: the single best-scored update) or Multi-Krum (mean of the ``m`` best)."""
    chosen = krum_select(deltas, f, m)
    return mean([deltas[i] for i in chosen])


def bulyan_select(deltas: Sequence[Weights], f: int) -> list[int]:
    """The ``theta = n - 2f`` updates Bulyan keeps: Krum applied repeatedly to what remains.

    Precondition: ``n >= 4f + 3``.
    """
    _check_f(f)
    check_batch(deltas)
    n = len(deltas)
    if n < 4 * f + 3:
        raise AggregationError(
            f"bulyan with f={f} needs n >= 4f + 3 = {4 * f + 3} updates, got {n}"
        )
    dist = pairwise_sq_distances(gram_matrix(deltas))
    remaining = list(range(n))
    chosen: list[int] = []
    for _ in range(n - 2 * f):
        best = _krum_order(dist[np.ix_(remaining, remaining)], f)[0]
        chosen.append(remaining.pop(best))
    return chosen


def _mean_nearest_median(rows: Array, drop: int) -> Array:
    """Per sorted row, the mean of the ``n - drop`` values nearest the row's median.

    The nearest values form a contiguous run of the sorted row, so dropping the end farther
    from the median ``drop`` times finds them; on a tie the larger value goes.
    """
    width, n = rows.shape
    median = median_of_sorted(rows)
    index = np.arange(width)
    lo = np.zeros(width, dtype=np.intp)
    hi = np.full(width, n - 1, dtype=np.intp)
    for _ in range(drop):
        drop_high = rows[index, hi] - median >= median - rows[index, lo]
        hi -= drop_high
        lo += ~drop_high
    prefix = np.zeros((width, n + 1), dtype=np.float64)
    np.cumsum(rows, axis=1, dtype=np.float64, out=prefix[:, 1:])
    result: Array = (prefix[index, hi + 1] - prefix[index, lo]) / (n - drop)
    return result


def bulyan(deltas: Sequence[Weights], f: int) -> Weights:
    """Bulyan: per coordinate, the mean of the ``theta - 2f`` selected values nearest the median.

    Ties in distance to the median keep the smaller value, so the result does not depend on the
    order of the batch.
    """
    chosen = bulyan_select(deltas, f)
    return coordinatewise(
        [deltas[i] for i in chosen],
        lambda stack: _mean_nearest_median(sort_columns(stack), 2 * f),
    )


def geometric_median_coefficients(
    deltas: Sequence[Weights],
    weights: Sequence[float] | None = None,
    *,
    eps: float = 1e-6,
    max_iter: int = 100,
    tol: float = 1e-8,
) -> F64:
    """Convex coefficients ``c`` with ``geometric_median = sum_i c_i * deltas[i]`` (Weiszfeld).

    Iterates ``c_i <- (a_i / max(eps, ||v - x_i||)) / sum_j (...)`` from the weighted mean until
    the objective ``sum_i a_i ||v - x_i||`` improves by less than ``tol`` (relative) or after
    ``max_iter`` rounds. All distances come from one Gram matrix, so each round is O(n^2).
    """
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    check_batch(deltas)
    n = len(deltas)
    alpha = np.asarray(normalise_weights(weights if weights is not None else [1.0] * n, n))
    gram = gram_matrix(deltas)
    coeffs: F64 = alpha.copy()
    previous = math.inf
    for _ in range(max_iter):
        distance = np.sqrt(sq_distances_to_combination(gram, coeffs))
        objective = float(alpha @ distance)
        if previous - objective <= tol * objective:
            break
        previous = objective
        beta = alpha / np.maximum(distance, eps)
        coeffs = beta / beta.sum()
    return coeffs


def geometric_median(
    deltas: Sequence[Weights],
    weights: Sequence[float] | None = None,
    *,
    eps: float = 1e-6,
    max_iter: int = 100,
    tol: float = 1e-8,
) -> Weights:
    """Smoothed geometric median (RFA): ``argmin_v sum_i a_i max(eps, ||v - x_i||)``."""
    coeffs = geometric_median_coefficients(deltas, weights, eps=eps, max_iter=max_iter, tol=tol)
    return linear_combination(deltas, [float(c) for c in coeffs])


def centered_clip(
    deltas: Sequence[Weights],
    tau: float,
    center: Weights | None = None,
    iters: int = 3,
) -> Weights:
    """Centered clipping: ``v <- v + mean_i clip_tau(x_i - v)``, ``iters`` times from ``center``.

    ``clip_tau(z) = z * min(1, tau / ||z||)``. ``center=None`` starts from the zero update; a
    strategy passes the previous round's aggregate. The result is within ``iters * tau`` of the
    center (L2), however far the faulty updates are.
    """
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    check_batch(deltas)
    n = len(deltas)
    # (np.zeros, not zeros_like: a lazy delta would be computed whole for its shape)
    start = center if center is not None else [np.zeros(t.shape, t.dtype) for t in deltas[0]]
    points = [*deltas, start]
    gram = gram_matrix(points, centre=start)  # v stays near the start: keep rounding small there
    coeffs: F64 = np.zeros(n + 1)
    coeffs[n] = 1.0
    for _ in range(iters):
        distance = np.sqrt(sq_distances_to_combination(gram, coeffs))[:n]
        far = distance > tau
        scale = np.ones(n)
        scale[far] = tau / distance[far]
        coeffs = coeffs * (1.0 - scale.mean())
        coeffs[:n] += scale / n
    return linear_combination(points, [float(c) for c in coeffs])
