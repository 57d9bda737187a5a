"""Property tests: permutation invariance, agreement with direct formulas, robustness bounds."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fedserver.strategies import (
    Weights,
    bulyan,
    centered_clip,
    coordinate_median,
    fedavg,
    geometric_median,
    global_norm,
    krum,
    krum_select,
    trimmed_mean,
)
from fedserver.strategies.tensors import gram_matrix, pairwise_sq_distances

SETTINGS = settings(max_examples=40, deadline=None)
honest_values = st.floats(-100, 100, allow_nan=False, width=64)
byzantine_values = st.floats(-1e12, 1e12, allow_nan=False, width=64)


Draw = Callable[[st.SearchStrategy[np.ndarray]], np.ndarray]


def batch(draw: Draw, n: int, dim: int, values: st.SearchStrategy[float]) -> list[Weights]:
    """n single-tensor updates of ``dim`` coordinates drawn from ``values``."""
    return [[draw(arrays(np.float64, (dim,), elements=values))] for _ in range(n)]


def random_batch(seed: int, n: int, shapes: tuple[tuple[int, ...], ...]) -> list[Weights]:
    """Continuous random updates (no ties almost surely), several tensors each."""
    rng = np.random.default_rng(seed)
    return [[rng.standard_normal(shape) for shape in shapes] for _ in range(n)]


def stacked(updates: list[Weights]) -> np.ndarray:
    """(n x d) matrix of flattened updates, for direct reference formulas."""
    return np.stack([np.concatenate([t.ravel() for t in u]) for u in updates])


def assert_weights_close(a: Weights, b: Weights, atol: float = 1e-9) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=atol, rtol=1e-9)


SHAPES = ((3,), (2, 2))


# --- agreement with direct formulas -------------------------------------------------------------


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 9))
def test_fedavg_matches_numpy(seed: int, n: int) -> None:
    # Prepare
    deltas = random_batch(seed, n, SHAPES)
    samples = np.random.default_rng(seed + 1).integers(1, 100, n)

    # Execute
    uniform = fedavg(deltas)
    weighted = fedavg(deltas, list(samples))

    # Assert
    for t in range(len(SHAPES)):
        stack = np.stack([d[t] for d in deltas])
        np.testing.assert_allclose(uniform[t], stack.mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(weighted[t], np.average(stack, axis=0, weights=samples))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9), offset=st.floats(-1e4, 1e4))
def test_gram_distances_match_direct(seed: int, n: int, offset: float) -> None:
    # Prepare: a common offset tests the translation that keeps cancellation small
    deltas = [[t + offset for t in u] for u in random_batch(seed, n, SHAPES)]
    flat = stacked(deltas)

    # Execute
    dist = pairwise_sq_distances(gram_matrix(deltas))

    # Assert
    direct = ((flat[:, None, :] - flat[None, :, :]) ** 2).sum(axis=2)
    np.testing.assert_allclose(dist, direct, rtol=1e-9, atol=1e-9)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 10), data=st.data())
def test_krum_matches_brute_force(seed: int, n: int, data: st.DataObject) -> None:
    # Prepare
    f = data.draw(st.integers(0, (n - 3) // 2))
    deltas = random_batch(seed, n, SHAPES)
    flat = stacked(deltas)

    # Execute
    chosen = krum_select(deltas, f)

    # Assert: score = sum of the n - f - 2 smallest squared distances to the others; exact ties
    # (mutual nearest neighbours when n - f - 2 == 1) go to the smaller total distance
    ranked = []
    for i in range(n):
        others = sorted(float(((flat[i] - flat[j]) ** 2).sum()) for j in range(n) if j != i)
        ranked.append((round(sum(others[: n - f - 2]), 9), round(sum(others), 9), i))
    assert chosen == [min(ranked)[2]]


# --- permutation invariance -----------------------------------------------------------------


@SETTINGS
@given(data=st.data(), n=st.integers(1, 8))
def test_coordinatewise_rules_are_permutation_invariant(data: st.DataObject, n: int) -> None:
    # Prepare: hypothesis values, ties included (these rules depend only on the value multiset)
    deltas = batch(data.draw, n, 3, honest_values)
    order = data.draw(st.permutations(range(n)))
    shuffled = [deltas[i] for i in order]

    # Execute / Assert
    assert_weights_close(coordinate_median(deltas), coordinate_median(shuffled))
    assert_weights_close(fedavg(deltas), fedavg(shuffled), atol=1e-9)
    if n >= 5:
        assert_weights_close(trimmed_mean(deltas, 0.2), trimmed_mean(shuffled, 0.2))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(7, 12), data=st.data())
def test_distance_rules_are_permutation_invariant(seed: int, n: int, data: st.DataObject) -> None:
    # Prepare: continuous data, so no exact score ties (which batch order would break)
    deltas = random_batch(seed, n, SHAPES)
    samples = [float(s) for s in np.random.default_rng(seed).integers(1, 50, n)]
    order = data.draw(st.permutations(range(n)))
    shuffled = [deltas[i] for i in order]

    # Execute / Assert
    assert_weights_close(fedavg(deltas, samples), fedavg(shuffled, [samples[i] for i in order]))
    assert_weights_close(krum(deltas, f=2), krum(shuffled, f=2))
    assert_weights_close(krum(deltas, f=2, m=3), krum(shuffled, f=2, m=3))
    assert_weights_close(bulyan(deltas, f=1), bulyan(shuffled, f=1))
    assert_weights_close(geometric_median(deltas), geometric_median(shuffled), atol=1e-6)
    assert_weights_close(centered_clip(deltas, 0.5), centered_clip(shuffled, 0.5))


# --- robustness bounds -------------------------------------------------------------------------


@st.composite
def attacked(draw: st.DrawFn, min_honest: int, f_of: str) -> tuple[list[Weights], list[Weights]]:
    """Honest updates plus f arbitrary ones, f as large as the rule tolerates."""
    h = draw(st.integers(min_honest, 9))
    # median: f < n/2; trimmed mean with beta 0.25: f <= floor(0.25 n)
    f = draw(st.integers(0, h - 1) if f_of == "median" else st.integers(0, h // 3))
    honest = batch(draw, h, 3, honest_values)
    byzantine = batch(draw, f, 3, byzantine_values)
    return honest, byzantine


def honest_range(honest: list[Weights]) -> tuple[np.ndarray, np.ndarray]:
    stack = np.stack([u[0] for u in honest])
    return stack.min(axis=0), stack.max(axis=0)


@SETTINGS
@given(case=attacked(1, "median"), data=st.data())
def test_median_bounded_by_honest_values(
    case: tuple[list[Weights], list[Weights]], data: st.DataObject
) -> None:
    # Prepare
    honest, byzantine = case
    mixed = data.draw(st.permutations(honest + byzantine))

    # Execute
    result = coordinate_median(mixed)[0]

    # Assert
    low, high = honest_range(honest)
    assert np.all(result >= low - 1e-9) and np.all(result <= high + 1e-9)


@SETTINGS
@given(case=attacked(3, "trimmed"), data=st.data())
def test_trimmed_mean_bounded_by_honest_values(
    case: tuple[list[Weights], list[Weights]], data: st.DataObject
) -> None:
    # Prepare
    honest, byzantine = case
    mixed = data.draw(st.permutations(honest + byzantine))
    beta = 0.25
    if math.floor(beta * len(mixed) + 1e-9) == 0:
        beta = 0.0  # too few to trim: then f == 0 and the plain mean is within range

    # Execute
    result = trimmed_mean(mixed, beta)[0]

    # Assert
    low, high = honest_range(honest)
    assert np.all(result >= low - 1e-6) and np.all(result <= high + 1e-6)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    f=st.integers(0, 3),
    extra=st.integers(0, 3),
    directions=arrays(np.float64, (3, 3), elements=st.floats(-1, 1)),
    scale=st.floats(1.0, 1e6),
)
def test_krum_never_picks_a_far_outlier(
    seed: int, f: int, extra: int, directions: np.ndarray, scale: float
) -> None:
    # Prepare: honest updates in the unit box [-1, 1]^3 (diameter D = 2 sqrt 3); f faulty ones
    # (possibly coinciding, to support each other) at distance > sqrt(n) * D from every honest
    # one. Then every faulty score exceeds every honest one, so Krum must pick an honest update.
    n = 2 * f + 3 + extra
    rng = np.random.default_rng(seed)
    honest: list[Weights] = [[rng.uniform(-1, 1, 3)] for _ in range(n - f)]
    far = (math.sqrt(n) + 1) * 2 * math.sqrt(3) + 1
    byzantine: list[Weights] = []
    for i in range(f):
        d = directions[i] if np.linalg.norm(directions[i]) > 0.1 else np.ones(3)
        byzantine.append([d / np.linalg.norm(d) * (far + scale)])
    mixed = byzantine + honest

    # Execute
    result = krum(mixed, f)[0]
    multi = krum(mixed, f, m=n - f)[0]

    # Assert
    low, high = honest_range(honest)
    assert np.all(result >= low) and np.all(result <= high)
    assert np.all(multi >= low - 1e-9) and np.all(multi <= high + 1e-9)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), f=st.integers(1, 2), data=st.data())
def test_bulyan_within_honest_spread_of_honest_range(
    seed: int, f: int, data: st.DataObject
) -> None:
    # Prepare: n = 4f + 3 with f arbitrary updates. Each kept value lies within the honest
    # values' largest distance from the coordinate median, which lies in the honest range.
    n = 4 * f + 3
    rng = np.random.default_rng(seed)
    honest: list[Weights] = [[rng.uniform(-1, 1, 4)] for _ in range(n - f)]
    byzantine = batch(data.draw, f, 4, byzantine_values)
    mixed = data.draw(st.permutations(honest + byzantine))

    # Execute
    result = bulyan(mixed, f)[0]

    # Assert
    low, high = honest_range(honest)
    spread = high - low
    assert np.all(result >= low - spread - 1e-9) and np.all(result <= high + spread + 1e-9)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(3, 8), data=st.data())
def test_geomed_bounded_under_minority_attack(seed: int, h: int, data: st.DataObject) -> None:
    # Prepare: b < h arbitrary updates. For the exact geometric median v and z the honest mean,
    # ||v - z|| <= 2 h r / (h - b) with r the largest honest distance from z.
    b = data.draw(st.integers(0, h - 1))
    rng = np.random.default_rng(seed)
    honest: list[Weights] = [[rng.standard_normal(3)] for _ in range(h)]
    byzantine: list[Weights] = [
        [rng.standard_normal(3) * data.draw(st.floats(1.0, 1e6))] for _ in range(b)
    ]
    z = np.mean([u[0] for u in honest], axis=0)
    r = max(float(np.linalg.norm(u[0] - z)) for u in honest)

    # Execute
    result = geometric_median(honest + byzantine, max_iter=500, tol=1e-12)[0]

    # Assert (small slack for the smoothed, iterative solution)
    assert float(np.linalg.norm(result - z)) <= 2 * h * r / (h - b) * 1.01 + 1e-6


@SETTINGS
@given(
    data=st.data(),
    n=st.integers(1, 6),
    tau=st.floats(0.01, 10),
    iters=st.integers(1, 4),
)
def test_centered_clip_moves_at_most_iters_tau(
    data: st.DataObject, n: int, tau: float, iters: int
) -> None:
    # Prepare
    deltas = batch(data.draw, n, 3, byzantine_values)
    center: Weights = [data.draw(arrays(np.float64, (3,), elements=honest_values))]

    # Execute
    result = centered_clip(deltas, tau, center=center, iters=iters)

    # Assert
    moved = global_norm([result[0] - center[0]])
    assert moved <= iters * tau * (1 + 1e-9) + 1e-6
