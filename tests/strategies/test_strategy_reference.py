"""Distance-based rules against brute-force references on models with a 1-element tensor.

A 1-element tensor (PPO's ``log_std`` for a 1-D action) gives the Gram matrix an (n x 1) column
block; these tests pin down that every coordinate of every update keeps its own row there, by
comparing Krum, Multi-Krum, Bulyan's selection and the geometric median with references that
compute each distance directly from the flattened float64 vectors.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from fedserver.strategies import (
    Weights,
    bulyan_select,
    geometric_median,
    krum,
    krum_select,
)
from fedserver.strategies.tensors import (
    GRAM_BLOCK_BYTES,
    _block_len,
    gram_matrix,
    pairwise_sq_distances,
)

F64 = npt.NDArray[np.float64]


def flat(batch: list[Weights]) -> F64:
    """The batch as an (n x d) float64 matrix, tensors concatenated in order."""
    return np.stack([np.concatenate([t.reshape(-1) for t in p]).astype(np.float64) for p in batch])


def true_distances(x: F64) -> F64:
    diff = x[:, None, :] - x[None, :, :]
    result: F64 = np.einsum("ijk,ijk->ij", diff, diff)
    return result


def ref_krum_order(dist: F64, f: int) -> list[int]:
    """Krum's ranking, best first, with the package's documented tie rules."""
    r = len(dist)
    k = min(max(r - f - 2, 1), r - 1)
    scores = [np.sort(np.delete(dist[i], i))[:k].sum() for i in range(r)]
    return [int(i) for i in np.lexsort((np.arange(r), dist.sum(axis=1), scores))]


def ref_bulyan_select(dist: F64, f: int) -> list[int]:
    remaining = list(range(len(dist)))
    chosen = []
    for _ in range(len(dist) - 2 * f):
        best = ref_krum_order(dist[np.ix_(remaining, remaining)], f)[0]
        chosen.append(remaining.pop(best))
    return chosen


def ref_geomed(x: F64, eps: float = 1e-6, iters: int = 2000) -> F64:
    """Weiszfeld iterations on the vectors themselves, run far past convergence."""
    v = x.mean(axis=0)
    for _ in range(iters):
        beta = 1.0 / np.maximum(np.linalg.norm(x - v, axis=1), eps)
        v = beta @ x / beta.sum()
    result: F64 = v
    return result


def log_std_attack(seed: int, n: int = 10, d: int = 2000, at: int = 4) -> list[Weights]:
    """n - 1 honest float32 updates of (d weights, 1 log_std), and at index ``at`` one that
    sends the honest mean for the weights and +2 for the log_std (its norm passes a 3x bound)."""
    rng = np.random.default_rng(seed)
    common = rng.standard_normal(d).astype(np.float32) * 0.05
    honest = [
        [
            common + rng.standard_normal(d).astype(np.float32) * 0.01,
            rng.standard_normal(1).astype(np.float32) * 0.01,
        ]
        for _ in range(n - 1)
    ]
    mean_w = np.mean([h[0] for h in honest], axis=0).astype(np.float32)
    attacker = [mean_w, np.array([2.0], dtype=np.float32)]
    return [*honest[:at], attacker, *honest[at:]]


@pytest.mark.parametrize("seed", range(5))
def test_gram_distances_exact_with_a_one_element_tensor(seed: int) -> None:
    # Prepare
    batch = log_std_attack(seed)

    # Execute
    dist = pairwise_sq_distances(gram_matrix(batch))

    # Assert
    np.testing.assert_allclose(dist, true_distances(flat(batch)), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_krum_and_multikrum_match_reference_and_skip_the_attacker(seed: int) -> None:
    # Prepare
    batch = log_std_attack(seed)
    x = flat(batch)
    order = ref_krum_order(true_distances(x), f=1)

    # Execute
    chosen = krum_select(batch, 1)
    multi = krum_select(batch, 1, None)
    result = krum(batch, 1, None)

    # Assert: the same choice as the reference, never the attacker (index 4)
    assert chosen == order[:1]
    assert sorted(multi) == sorted(order[: len(batch) - 1])
    assert 4 not in multi
    np.testing.assert_allclose(result[1], x[multi, -1:].mean(axis=0), rtol=1e-6)
    assert abs(float(result[1][0])) < 0.05  # the honest log_std deltas are ~0.01


@pytest.mark.parametrize("seed", range(3))
def test_bulyan_selection_matches_reference(seed: int) -> None:
    # Prepare: Bulyan with f = 1 needs n >= 7
    batch = log_std_attack(seed, n=9, at=2)

    # Execute
    chosen = bulyan_select(batch, 1)

    # Assert
    assert chosen == ref_bulyan_select(true_distances(flat(batch)), 1)


@pytest.mark.parametrize("seed", range(3))
def test_geomed_matches_weiszfeld_on_the_vectors(seed: int) -> None:
    # Prepare
    batch = log_std_attack(seed)
    x = flat(batch)

    # Execute
    result = geometric_median(batch, max_iter=2000, tol=0.0)

    # Assert: the attacker pulls the log_std a little, as a geometric median allows, not by
    # most of its +2 (1.56 when the Gram matrix mixed the rows up)
    expected = ref_geomed(x)
    np.testing.assert_allclose(np.concatenate(result).astype(np.float64), expected, atol=1e-5)
    assert abs(float(result[1][0])) < 0.2


def test_gram_tensor_one_longer_than_a_block() -> None:
    # Prepare: the last column block of this tensor is 1 wide, a strided view of the block
    # buffer (so unlike a 1-element tensor's block it was never sorted in place)
    n = 10
    step = _block_len(4, rows=n, budget=GRAM_BLOCK_BYTES // 2)
    rng = np.random.default_rng(7)
    batch = [[rng.standard_normal(step + 1).astype(np.float32)] for _ in range(n)]

    # Execute
    dist = pairwise_sq_distances(gram_matrix(batch))

    # Assert
    np.testing.assert_allclose(dist, true_distances(flat(batch)), rtol=1e-9)
