"""Composed strategies: synchronous FedAvg variants, state persistence, failure atomicity."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver.strategies import (
    Adam,
    AggregationError,
    AvgM,
    CenteredClip,
    ClientUpdate,
    FedAvg,
    FedAvgConfig,
    GeometricMedian,
    Krum,
    Mean,
    Median,
    Strategy,
    Weights,
)


def update(
    delta: list[float], samples: int = 1, staleness: int = 0, cid: str = "r"
) -> ClientUpdate:
    """An update whose client started from the zero model (weights == delta)."""
    d = [np.array(delta, dtype=np.float32)]
    return ClientUpdate(client_id=cid, weights=d, delta=d, num_samples=samples, staleness=staleness)


GLOBAL: Weights = [np.array([10.0, 20.0], dtype=np.float32)]


def test_fedavg_default_adds_uniform_mean() -> None:
    # Prepare
    strategy = FedAvg()

    # Execute
    new = strategy.aggregate(GLOBAL, [update([1.0, 2.0], 1), update([3.0, 6.0], 9)])

    # Assert
    np.testing.assert_allclose(new[0], [12.0, 24.0])
    assert new[0].dtype == np.float32
    assert strategy.synchronous and strategy.max_staleness == 0
    np.testing.assert_array_equal(GLOBAL[0], [10.0, 20.0])


def test_fedavg_weighted_by_samples() -> None:
    strategy = FedAvg(FedAvgConfig(aggregator=Mean(weighted=True)))
    new = strategy.aggregate(GLOBAL, [update([1.0, 2.0], 1), update([3.0, 6.0], 3)])
    np.testing.assert_allclose(new[0], [12.5, 25.0])


def test_robust_round_ignores_outlier() -> None:
    strategy = FedAvg(FedAvgConfig(aggregator=Median()))
    updates = [update([1.0, 1.0]), update([2.0, 2.0]), update([1e6, -1e6])]
    # per coordinate: median(1, 2, 1e6) = 2 and median(1, 2, -1e6) = 1
    np.testing.assert_allclose(strategy.aggregate(GLOBAL, updates)[0], [12.0, 21.0])


def test_synchronous_round_rejects_stale_update() -> None:
    with pytest.raises(AggregationError, match="1 versions stale"):
        FedAvg().aggregate(GLOBAL, [update([1.0, 1.0], staleness=1)])


def test_empty_round_is_an_aggregation_error() -> None:
    with pytest.raises(AggregationError, match="no updates"):
        FedAvg().aggregate(GLOBAL, [])


def test_proximal_mu_is_announced() -> None:
    assert FedAvg(FedAvgConfig(proximal_mu=0.01)).client_config() == {"proximal_mu": 0.01}
    assert FedAvg().client_config() == {}
    with pytest.raises(ValueError, match="proximal_mu"):
        FedAvgConfig(proximal_mu=-1.0)


def _rounds() -> list[list[ClientUpdate]]:
    return [
        [update([1.0, -1.0]), update([3.0, 1.0]), update([2.0, 0.0])],
        [update([0.5, 0.5]), update([-1.0, 2.0]), update([0.0, 1.0])],
        [update([2.0, 2.0]), update([1.0, 1.0]), update([3.0, -3.0])],
    ]


@pytest.mark.parametrize(
    "config",
    [
        FedAvgConfig(optimiser=Adam(lr=0.1)),
        FedAvgConfig(optimiser=AvgM(momentum=0.5)),
        FedAvgConfig(aggregator=CenteredClip(tau=0.7, iters=2), optimiser=Adam(lr=0.1)),
    ],
    ids=["adam", "avgm", "centered-clip+adam"],
)
def test_restored_strategy_produces_the_same_next_output(config: FedAvgConfig) -> None:
    # Prepare: run two rounds, persist, restore into a fresh strategy
    original = FedAvg(config)
    weights = GLOBAL
    for batch in _rounds()[:2]:
        weights = original.aggregate(weights, batch)
    saved = original.state_dict()
    restored: Strategy = FedAvg(config)
    restored.load_state_dict(saved)

    # Execute
    expected = original.aggregate(weights, _rounds()[2])
    actual = restored.aggregate(weights, _rounds()[2])

    # Assert: identical, and the state really mattered (a fresh strategy differs)
    np.testing.assert_array_equal(actual[0], expected[0])
    fresh = FedAvg(config).aggregate(weights, _rounds()[2])
    assert not np.allclose(fresh[0], expected[0])


def test_state_dict_is_a_copy() -> None:
    strategy = FedAvg(FedAvgConfig(optimiser=AvgM()))
    strategy.aggregate(GLOBAL, _rounds()[0])
    state = strategy.state_dict()
    state["opt.m.0"][:] = 1e9
    assert not np.any(strategy.state_dict()["opt.m.0"] == 1e9)


def test_failed_aggregation_leaves_state_unchanged() -> None:
    # Prepare: Krum(f=1) needs 5 updates; the first round succeeds
    strategy = FedAvg(FedAvgConfig(aggregator=Krum(f=1), optimiser=Adam()))
    five = [update([float(i), 0.0]) for i in range(5)]
    strategy.aggregate(GLOBAL, five)
    before = strategy.state_dict()

    # Execute
    with pytest.raises(AggregationError, match="got 4"):
        strategy.aggregate(GLOBAL, five[:4])

    # Assert
    after = strategy.state_dict()
    assert sorted(after) == sorted(before)
    for key in before:
        np.testing.assert_array_equal(after[key], before[key])


def test_load_state_dict_rejects_foreign_state() -> None:
    with pytest.raises(ValueError, match="unknown state keys"):
        FedAvg().load_state_dict({"momentum": np.zeros(1)})
    with pytest.raises(ValueError, match="expects state keys"):
        FedAvg().load_state_dict({"opt.m.0": np.zeros(2)})
    with pytest.raises(ValueError, match="keeps no previous"):
        FedAvg().load_state_dict({"agg.previous.0": np.zeros(2)})
    with pytest.raises(ValueError, match="previous-aggregate keys"):
        FedAvg(FedAvgConfig(aggregator=CenteredClip())).load_state_dict(
            {"agg.previous.1": np.zeros(2)}
        )


def test_centered_clip_strategy_centres_on_previous_aggregate() -> None:
    # Round 1 from centre 0 with tau=1: deltas 3 and 5 are clipped to 1 -> g1 = 1.
    # Round 2 from centre g1 = 1: 3 - 1 and 5 - 1 clipped to 1 -> g2 = 2 (not 1 again).
    strategy = FedAvg(FedAvgConfig(aggregator=CenteredClip(tau=1.0, iters=1)))
    zero: Weights = [np.zeros(1, dtype=np.float32)]
    batch = [update([3.0]), update([5.0])]

    first = strategy.aggregate(zero, batch)
    second = strategy.aggregate(zero, batch)

    np.testing.assert_allclose(first[0], [1.0])
    np.testing.assert_allclose(second[0], [2.0])


def test_geomed_ignores_a_claimed_sample_count() -> None:
    # Prepare: 9 honest robots at 40k samples, one sign-flipping robot at 3x length claiming
    # the cap of 10^6 (73 % of the weight, had the rule been weighted)
    rng = np.random.default_rng(0)
    direction = rng.standard_normal(50)
    direction /= np.linalg.norm(direction)
    honest = [direction + rng.standard_normal(50) * 0.05 for _ in range(9)]
    updates = [update(list(h), 40_000, cid=f"h{i}") for i, h in enumerate(honest)]
    updates.append(update(list(-3.0 * direction), 1_000_000, cid="attacker"))
    strategy = FedAvg(FedAvgConfig(aggregator=GeometricMedian()))

    # Execute
    new = strategy.aggregate([np.zeros(50, dtype=np.float32)], updates)

    # Assert: the aggregate stays with the honest robots
    cosine = float(new[0] @ direction / np.linalg.norm(new[0]))
    assert cosine > 0.99
