"""Staleness functions and the asynchronous schedules' arithmetic."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fedserver.strategies import (
    SGD,
    AggregationError,
    ClientUpdate,
    ConstantStaleness,
    FedAsync,
    FedAsyncConfig,
    FedBuff,
    FedBuffConfig,
    HingeStaleness,
    Krum,
    PolynomialStaleness,
    Weights,
    constant_staleness,
    hinge_staleness,
    polynomial_staleness,
)


def update(
    weights: list[float], base: list[float], staleness: int = 0, cid: str = "robot"
) -> ClientUpdate:
    """A client's model trained from ``base``; its delta is the difference."""
    w = [np.array(weights, dtype=np.float32)]
    return ClientUpdate(
        client_id=cid,
        weights=w,
        delta=[w[0] - np.array(base, dtype=np.float32)],
        num_samples=10,
        staleness=staleness,
    )


# --- staleness functions ------------------------------------------------------------------------


def test_staleness_functions_by_hand() -> None:
    assert constant_staleness(0) == constant_staleness(7) == 1.0
    assert polynomial_staleness(0, 0.5) == 1.0
    assert polynomial_staleness(3, 0.5) == pytest.approx(0.5)  # 1 / sqrt(4)
    assert polynomial_staleness(1, 2.0) == pytest.approx(0.25)
    assert hinge_staleness(2, a=1.0, b=2) == 1.0
    assert hinge_staleness(3, a=1.0, b=2) == pytest.approx(0.5)
    assert hinge_staleness(5, a=1.0, b=2) == pytest.approx(0.25)
    assert hinge_staleness(14, a=10.0, b=4) == pytest.approx(1 / 101)


@pytest.mark.parametrize(
    "fn", [ConstantStaleness(), PolynomialStaleness(a=0.7), HingeStaleness(a=3.0, b=2)]
)
def test_staleness_functions_start_at_one_and_never_increase(
    fn: ConstantStaleness | PolynomialStaleness | HingeStaleness,
) -> None:
    values = [fn(t) for t in range(30)]
    assert values[0] == 1.0
    assert all(later <= earlier for earlier, later in itertools.pairwise(values))
    assert all(v > 0 for v in values)


def test_staleness_parameter_errors() -> None:
    with pytest.raises(ValueError, match="staleness"):
        polynomial_staleness(-1, 0.5)
    with pytest.raises(ValueError, match="a must"):
        PolynomialStaleness(a=0.0)
    with pytest.raises(ValueError, match="b must"):
        HingeStaleness(b=-1)


# --- FedAsync ------------------------------------------------------------------------------------


GLOBAL: Weights = [np.array([4.0], dtype=np.float32)]


def test_fedasync_mixes_the_client_model() -> None:
    # Prepare: alpha 0.5, s(t) = 1 / (1 + t); the client trained from an older base (0)
    strategy = FedAsync(FedAsyncConfig(alpha=0.5, staleness=PolynomialStaleness(a=1.0)))

    # Execute
    fresh = strategy.aggregate(GLOBAL, [update([8.0], base=[4.0], staleness=0)])
    stale = strategy.aggregate(GLOBAL, [update([8.0], base=[0.0], staleness=1)])

    # Assert: a = 0.5 -> 6;  a = 0.25 -> 0.75 * 4 + 0.25 * 8 = 5 (the model, not the delta 8)
    np.testing.assert_allclose(fresh[0], [6.0])
    np.testing.assert_allclose(stale[0], [5.0])
    assert stale[0].dtype == np.float32
    assert not strategy.synchronous and strategy.buffer_size == 1


def test_fedasync_applies_several_updates_in_order() -> None:
    # 4 -> 0.5 * 4 + 0.5 * 8 = 6 -> 0.5 * 6 + 0.5 * 0 = 3
    strategy = FedAsync(FedAsyncConfig(alpha=0.5, staleness=ConstantStaleness()))
    new = strategy.aggregate(GLOBAL, [update([8.0], [4.0]), update([0.0], [4.0])])
    np.testing.assert_allclose(new[0], [3.0])


def test_fedasync_max_staleness() -> None:
    strategy = FedAsync(FedAsyncConfig(max_staleness=3))
    assert strategy.accepts_staleness(3) and not strategy.accepts_staleness(4)
    with pytest.raises(AggregationError, match="4 versions stale"):
        strategy.aggregate(GLOBAL, [update([1.0], [0.0], staleness=4)])
    unbounded = FedAsync(FedAsyncConfig(max_staleness=None))
    assert unbounded.accepts_staleness(10**6)


def test_fedasync_config_errors() -> None:
    with pytest.raises(ValueError, match="alpha"):
        FedAsyncConfig(alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        FedAsyncConfig(alpha=1.5)
    with pytest.raises(ValueError, match="max_staleness"):
        FedAsyncConfig(max_staleness=-1)


def test_fedasync_announces_proximal_mu() -> None:
    assert FedAsync(FedAsyncConfig(proximal_mu=0.1)).client_config() == {"proximal_mu": 0.1}


# --- FedBuff -------------------------------------------------------------------------------------


def test_fedbuff_scales_stale_deltas_then_steps() -> None:
    # Prepare: s(t) = 1/sqrt(1+t); deltas 2 (t=0) and 4 (t=3) -> 2 and 2 -> mean 2; lr 0.5 -> +1
    strategy = FedBuff(
        FedBuffConfig(buffer_size=2, optimiser=SGD(lr=0.5), staleness=PolynomialStaleness(a=0.5))
    )
    base: Weights = [np.array([10.0], dtype=np.float32)]

    # Execute
    new = strategy.aggregate(
        base, [update([12.0], [10.0], staleness=0), update([9.0], [5.0], staleness=3)]
    )

    # Assert
    np.testing.assert_allclose(new[0], [11.0])
    assert not strategy.synchronous and strategy.buffer_size == 2


def test_fedbuff_rejects_too_stale() -> None:
    strategy = FedBuff(FedBuffConfig(buffer_size=1, max_staleness=2))
    with pytest.raises(AggregationError, match="at most 2"):
        strategy.aggregate(GLOBAL, [update([1.0], [0.0], staleness=3)])


def test_fedbuff_robust_buffer_must_fit_the_rule() -> None:
    with pytest.raises(ValueError, match="buffer_size=6"):
        FedBuffConfig(buffer_size=6, aggregator=Krum(f=2))  # needs 7
    FedBuffConfig(buffer_size=7, aggregator=Krum(f=2))
    with pytest.raises(ValueError, match="buffer_size"):
        FedBuffConfig(buffer_size=0)


def test_fedbuff_with_krum_drops_the_outlier() -> None:
    strategy = FedBuff(
        FedBuffConfig(buffer_size=5, aggregator=Krum(f=1), staleness=ConstantStaleness())
    )
    zero: Weights = [np.zeros(1, dtype=np.float32)]
    updates = [update([v], [0.0], staleness=2) for v in (0.0, 1.0, 2.0, 3.0, 100.0)]
    np.testing.assert_allclose(strategy.aggregate(zero, updates)[0], [2.0])
