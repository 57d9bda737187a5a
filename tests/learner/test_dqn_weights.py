"""Federated weights out and in: names, order, copies, the target-follows rule and errors."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces

from fedclient.learner.ddqn import DQNAgent, DQNConfig

SMALL = DQNConfig(hidden_sizes=(8, 4), batch_size=4, burn_in=4, seed=1)


def _q(network: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        result: np.ndarray = network(torch.from_numpy(obs)).numpy()
    return result


def test_weights_are_named_float32_arrays_in_layer_order() -> None:
    weights = DQNAgent((3,), 2, SMALL).get_weights()
    assert list(weights) == [
        "hidden1.weight",
        "hidden1.bias",
        "hidden2.weight",
        "hidden2.bias",
        "output.weight",
        "output.bias",
    ]
    assert [w.shape for w in weights.values()] == [(8, 3), (8,), (4, 8), (4,), (2, 4), (2,)]
    assert all(w.dtype == np.float32 for w in weights.values())


def test_default_network_has_the_papers_layers() -> None:
    weights = DQNAgent((7,), 3).get_weights()
    widths = [w.shape[0] for name, w in weights.items() if name.endswith(".bias")]
    assert widths == [128, 128, 64, 64, 32, 32, 3]


def test_get_weights_returns_copies() -> None:
    agent = DQNAgent((3,), 2, SMALL)
    weights = agent.get_weights()
    weights["output.bias"][:] = 123.0
    assert not np.any(agent.get_weights()["output.bias"] == 123.0)


def test_same_seed_same_initial_weights_different_seed_different() -> None:
    a = DQNAgent((3,), 2, SMALL).get_weights()
    b = DQNAgent((3,), 2, SMALL).get_weights()
    c = DQNAgent((3,), 2, DQNConfig(hidden_sizes=(8, 4), batch_size=4, burn_in=4, seed=2))
    assert all(np.array_equal(a[n], b[n]) for n in a)
    assert not np.array_equal(a["hidden1.weight"], c.get_weights()["hidden1.weight"])


def test_round_trip_makes_both_networks_compute_the_global_model() -> None:
    source = DQNAgent((3,), 2, SMALL)
    other = DQNConfig(hidden_sizes=(8, 4), batch_size=4, burn_in=4, seed=7)
    agent = DQNAgent((3,), 2, other)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    agent.set_weights(source.get_weights())
    np.testing.assert_array_equal(_q(agent.online, obs), _q(source.online, obs))
    np.testing.assert_array_equal(_q(agent.target, obs), _q(source.online, obs))


def test_target_can_be_left_alone_by_config_or_per_call() -> None:
    global_model = DQNAgent((3,), 2, SMALL).get_weights()
    other = DQNConfig(
        hidden_sizes=(8, 4), batch_size=4, burn_in=4, seed=7, target_follows_global=False
    )
    agent = DQNAgent((3,), 2, other)
    before = agent.target.get_parameter("output.weight").detach().clone()
    agent.set_weights(global_model)
    assert torch.equal(agent.target.get_parameter("output.weight"), before)
    agent.set_weights(global_model, sync_target=True)
    assert torch.equal(
        agent.target.get_parameter("output.weight"), agent.online.get_parameter("output.weight")
    )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda w: w.pop("hidden2.bias"), r"missing \['hidden2.bias'\]"),
        (lambda w: w.update(extra=np.zeros(1, np.float32)), r"extra \['extra'\]"),
        (lambda w: w.update({"output.weight": np.zeros((4, 2), np.float32)}), "output.weight"),
        (lambda w: w["hidden1.bias"].__setitem__(0, np.nan), "hidden1.bias has non-finite"),
    ],
)
def test_mismatched_weights_raise_and_leave_the_agent_unchanged(
    change: Callable[[dict[str, np.ndarray]], object], message: str
) -> None:
    agent = DQNAgent((3,), 2, SMALL)
    before = agent.get_weights()
    bad = {name: value + 1.0 for name, value in before.items()}
    change(bad)
    with pytest.raises(ValueError, match=message):
        agent.set_weights(bad)
    after = agent.get_weights()
    assert all(np.array_equal(before[n], after[n]) for n in before)


def test_for_env_checks_the_spaces(corridor: Any) -> None:
    agent = DQNAgent.for_env(corridor, SMALL)
    assert (agent.obs_shape, agent.n_actions) == ((5,), 2)
    corridor.action_space = spaces.Box(-1.0, 1.0, shape=(1,))
    with pytest.raises(ValueError, match="action space must be Discrete"):
        DQNAgent.for_env(corridor, SMALL)
