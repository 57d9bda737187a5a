"""Batch rules: the same updates in any arrival order give the same bits; a float16 model's
sums run in float32."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fedserver.strategies import (
    Adam,
    CenteredClip,
    ClientUpdate,
    FedAvg,
    FedAvgConfig,
    GeometricMedian,
    Mean,
    Weights,
    fedavg,
)
from fedserver.strategies.aggregators import Aggregator


def _batch(n: int = 7, d: int = 20_000, seed: int = 0) -> list[ClientUpdate]:
    """n float32 updates of two tensors; samples differ, so the weighted mean is not uniform."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        delta = [
            rng.standard_normal(d).astype(np.float32) * 0.01,
            rng.standard_normal((3, 5)).astype(np.float32),
        ]
        out.append(ClientUpdate(client_id=f"r{i}", weights=delta, delta=delta, num_samples=i + 1))
    return out


GLOBAL: Weights = [np.ones(20_000, dtype=np.float32), np.zeros((3, 5), dtype=np.float32)]


@pytest.mark.parametrize(
    "aggregator",
    [GeometricMedian(), CenteredClip(tau=0.5), Mean(weighted=True)],
    ids=["geomed", "centered_clip", "weighted_mean"],
)
def test_arrival_order_changes_no_bit(aggregator: Aggregator) -> None:
    # Prepare: two rounds, so centered clipping has a previous aggregate to clip around
    first, second = _batch(seed=1), _batch(seed=2)
    orders = list(itertools.islice(itertools.permutations(range(len(second))), 0, 5040, 997))

    # Execute
    results = []
    for order in orders:
        strategy = FedAvg(FedAvgConfig(aggregator=aggregator))
        strategy.aggregate(GLOBAL, first[::-1])
        results.append(strategy.aggregate(GLOBAL, [second[i] for i in order]))

    # Assert
    assert len(orders) > 3
    for result in results[1:]:
        for a, b in zip(results[0], result, strict=True):
            np.testing.assert_array_equal(a, b)


def test_float16_mean_is_correctly_rounded() -> None:
    rng = np.random.default_rng(4)
    deltas = [[rng.standard_normal(10_000).astype(np.float16)] for _ in range(11)]
    exact = np.mean([d[0].astype(np.float64) for d in deltas], axis=0)

    actual = fedavg(deltas)[0]

    assert actual.dtype == np.float16
    ulp = np.spacing(np.abs(exact).astype(np.float16)).astype(np.float64)
    assert float(np.max(np.abs(actual - exact) / ulp)) <= 0.5 + 1e-3


def test_adam_keeps_a_float16_models_moments_in_float32() -> None:
    # Prepare: g = 1e-4, so (1 - beta2) g^2 = 1e-10, below float16's resolution near tau^2
    w = [np.zeros(4, dtype=np.float16)]
    g = [np.full(4, 1e-4, dtype=np.float16)]
    adam = Adam()

    # Execute
    new, state = adam.step(w, g, {})

    # Assert: the moments are float32 and v is what float64 gives; the weights stay float16
    assert new[0].dtype == np.float16
    assert state["m.0"].dtype == np.float32 and state["v.0"].dtype == np.float32
    expected_v = 0.99 * 1e-6 + 0.01 * float(np.float16(1e-4)) ** 2
    np.testing.assert_allclose(state["v.0"], expected_v, rtol=1e-6)
