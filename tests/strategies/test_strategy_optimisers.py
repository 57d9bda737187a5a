"""Server optimisers against hand-computed one- and two-step values."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from fedserver.strategies import SGD, Adagrad, Adam, AggregationError, AvgM, Yogi
from fedserver.strategies.optimisers import OptState, ServerOptimiser


def run(optimiser: ServerOptimiser, start: float, grads: list[float]) -> list[float]:
    """Apply scalar pseudo-gradients one after another; return the weight after each step."""
    weights = [np.array([start])]
    state: OptState = {}
    seen = []
    for g in grads:
        weights, state = optimiser.step(weights, [np.array([g])], state)
        seen.append(float(weights[0][0]))
    return seen


def test_sgd_scales_by_lr() -> None:
    assert run(SGD(lr=0.5), 1.0, [2.0, -4.0]) == pytest.approx([2.0, 0.0])


def test_sgd_lr_one_is_fedavg() -> None:
    assert run(SGD(), 1.0, [0.25]) == [1.25]


def test_avgm_two_steps() -> None:
    # m1 = 2 -> w = 3;  m2 = 0.5 * 2 + 2 = 3 -> w = 6
    assert run(AvgM(lr=1.0, momentum=0.5), 1.0, [2.0, 2.0]) == pytest.approx([3.0, 6.0])


def test_adam_two_steps() -> None:
    # v starts at tau^2 = 1. Step 1, g=1: m = 0.5, v = 0.5*1 + 0.5*1 = 1, w += 0.5/(1+1) = 0.25.
    # Step 2, g=1: m = 0.75, v = 1, w += 0.75/2 = 0.375.
    adam = Adam(lr=1.0, beta1=0.5, beta2=0.5, tau=1.0)
    assert run(adam, 0.0, [1.0, 1.0]) == pytest.approx([0.25, 0.625])


def test_yogi_two_steps_differs_from_adam() -> None:
    # Step 1, g=1: v = 1 - 0.75 * 1 * sign(0) = 1, m = 0.5, w = 0.25.
    # Step 2, g=2: m = 0.25 + 1 = 1.25, v = 1 - 0.75 * 4 * sign(1 - 4) = 4, w += 1.25/(2+1).
    yogi = Yogi(lr=1.0, beta1=0.5, beta2=0.25, tau=1.0)
    assert run(yogi, 0.0, [1.0, 2.0]) == pytest.approx([0.25, 0.25 + 1.25 / 3.0])
    # Adam with the same numbers: v = 0.25 * 1 + 0.75 * 4 = 3.25
    adam = Adam(lr=1.0, beta1=0.5, beta2=0.25, tau=1.0)
    assert run(adam, 0.0, [1.0, 2.0])[1] == pytest.approx(0.25 + 1.25 / (3.25**0.5 + 1.0))


def test_adagrad_two_steps() -> None:
    # v starts at 9. g=4: v = 25, w += 4 / (5 + 3) = 0.5.  g=12: v = 169, w += 12 / 16 = 0.75.
    assert run(Adagrad(lr=1.0, tau=3.0), 0.0, [4.0, 12.0]) == pytest.approx([0.5, 1.25])


def test_step_leaves_inputs_and_state_unmodified() -> None:
    # Prepare
    adam = Adam()
    weights = [np.array([1.0, 2.0], np.float32)]
    grad = [np.array([0.5, -0.5], np.float32)]
    _, state = adam.step(weights, grad, {})
    frozen = {k: v.copy() for k, v in state.items()}

    # Execute
    new_weights, _ = adam.step(weights, grad, state)

    # Assert
    np.testing.assert_array_equal(weights[0], [1.0, 2.0])
    for key, value in frozen.items():
        np.testing.assert_array_equal(state[key], value)
    assert new_weights[0].dtype == np.float32


def test_state_keys_and_validation() -> None:
    _, state = Yogi().step([np.zeros(2), np.zeros(3)], [np.ones(2), np.ones(3)], {})
    assert sorted(state) == ["m.0", "m.1", "v.0", "v.1"]
    Yogi().validate_state(state)
    with pytest.raises(ValueError, match="expects state keys"):
        AvgM().validate_state(state)
    with pytest.raises(ValueError, match="expects state keys"):
        SGD().validate_state({"m.0": np.zeros(1)})


def test_state_from_another_model_is_an_aggregation_error() -> None:
    _, state = AvgM().step([np.zeros(2)], [np.ones(2)], {})
    with pytest.raises(AggregationError, match="different model"):
        AvgM().step([np.zeros(3)], [np.ones(3)], state)


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: SGD(lr=0.0), "server_lr"),
        (lambda: AvgM(momentum=1.0), "momentum"),
        (lambda: Adam(beta1=-0.1), "beta1"),
        (lambda: Yogi(beta2=1.0), "beta2"),
        (lambda: Adagrad(tau=0.0), "tau"),
    ],
)
def test_invalid_parameters(factory: Callable[[], object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        factory()
