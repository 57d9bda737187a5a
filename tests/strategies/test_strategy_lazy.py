"""Lazy deltas (fedserver.strategies.lazy): the same bits as the eager expressions, for every
rule that reads them; the server's memory at a robust round's close is tested in
tests/federation/test_robust_close_memory.py."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from fedserver.strategies import ClientUpdate, make_strategy
from fedserver.strategies.lazy import LazyTensor, as_arrays, lazy_delta, lazy_sum


def _bits(a: Any) -> np.ndarray:
    array = np.asarray(a)
    return array.view(f"u{array.dtype.itemsize}")


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_a_lazy_delta_is_the_eager_expression_bit_for_bit(dtype: npt.DTypeLike) -> None:
    # Prepare: weights and base of an odd shape; the server's expressions: the delta, scaled
    # to a norm bound (a 0-d array of the dtype), then by a staleness factor (a Python float)
    rng = np.random.default_rng(3)
    w = rng.standard_normal((37, 29)).astype(dtype)
    b = rng.standard_normal((37, 29)).astype(dtype)
    bound = np.asarray(0.731, dtype=dtype)
    eager = np.multiply((w - b) * bound, 0.37).astype(dtype, copy=False)
    eager_weights = (b + (w - b) * bound).astype(dtype)
    w0, b0 = w.copy(), b.copy()

    # Execute
    lazy = lazy_delta(w, b).times(bound).times(0.37)
    bounded = lazy_sum(b, lazy_delta(w, b).times(bound))

    # Assert: whole, and every slice of the flat form (odd bounds, past the end, empty)
    assert lazy.shape == (37, 29) and lazy.dtype == dtype and lazy.size == 37 * 29
    np.testing.assert_array_equal(_bits(lazy), _bits(eager))
    np.testing.assert_array_equal(_bits(bounded), _bits(eager_weights))
    flat = lazy.flat()
    for start, stop in [(0, 1), (5, 300), (299, 1073), (1000, 5000), (40, 40)]:
        np.testing.assert_array_equal(_bits(flat[start:stop]), _bits(eager.reshape(-1)[start:stop]))
    np.testing.assert_array_equal(_bits(lazy[3]), _bits(eager[3]))  # (other keys: computed whole)
    row = np.empty(50, dtype)  # into a block's row: in place, or cast from another dtype
    lazy.read_into(700, row)
    np.testing.assert_array_equal(_bits(row), _bits(eager.reshape(-1)[700:750]))
    wide = np.empty(50, np.float64)
    lazy.read_into(700, wide)
    np.testing.assert_array_equal(wide, eager.reshape(-1)[700:750].astype(np.float64))
    assert len(lazy) == 37
    np.testing.assert_array_equal(_bits(w), _bits(w0))  # the inputs are only read
    np.testing.assert_array_equal(_bits(b), _bits(b0))


def test_a_lazy_delta_refuses_tensors_of_different_sizes() -> None:
    with pytest.raises(ValueError, match="6 elements minus one of 5"):
        lazy_delta(np.zeros(6, np.float32), np.zeros(5, np.float32))


def _batch(lazy: bool, stale: bool) -> list[ClientUpdate]:
    rng = np.random.default_rng(11)
    base = [
        rng.standard_normal((40, 30)).astype(np.float32),
        rng.standard_normal(7).astype(np.float32),
    ]
    updates = []
    for i in range(9):
        weights = [t + rng.standard_normal(t.shape).astype(np.float32) * (1 + i % 3) for t in base]
        if i == 8:  # an outlier
            weights = [t + np.float32(50) for t in base]
        delta = (
            as_arrays([lazy_delta(w, b) for w, b in zip(weights, base, strict=True)])
            if lazy
            else [w - b for w, b in zip(weights, base, strict=True)]
        )
        updates.append(
            ClientUpdate(
                client_id=f"r{i}",
                weights=weights,
                delta=delta,
                num_samples=10 + i,
                staleness=i % 3 if stale else 0,
            )
        )
    return updates


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("median", {}),
        ("trimmed_mean", {"beta": "0.2"}),
        ("krum", {"f": "2"}),
        ("multikrum", {"f": "2"}),
        ("bulyan", {"f": "1"}),
        ("geomed", {}),
        ("centered_clip", {"clip_tau": "0.5"}),
        ("fedbuff", {"aggregator": "median", "buffer_size": "9", "max_staleness": "5"}),
        ("fedbuff", {"aggregator": "geomed", "buffer_size": "9", "max_staleness": "5"}),
        ("fedbuff", {"aggregator": "mean", "buffer_size": "9", "max_staleness": "5"}),
    ],
)
def test_every_rule_gives_the_same_bits_from_lazy_deltas(name: str, params: dict[str, str]) -> None:
    # Prepare: the same batch with eager and with lazy deltas (FedBuff: stale updates, so the
    # deltas are scaled by the staleness function)
    stale = name == "fedbuff"
    start = [np.full(t.shape, 0.25, np.float32) for t in _batch(False, stale)[0].weights]

    # Execute: two rounds each (centered clipping centres the second on the first aggregate)
    results = []
    for lazy in (False, True):
        strategy = make_strategy(name, params)
        first = strategy.aggregate(start, _batch(lazy, stale))
        results.append([first, strategy.aggregate(first, _batch(lazy, stale))])

    # Assert
    for eager, lazy_result in zip(results[0], results[1], strict=True):
        for a, b in zip(eager, lazy_result, strict=True):
            assert isinstance(b, np.ndarray) and not isinstance(b, LazyTensor)
            np.testing.assert_array_equal(_bits(a), _bits(b))
