"""The update rule on a linear Q-function with hand-set weights, checked against hand algebra.

With ``hidden_sizes=()`` the Q-network is ``Q(s) = W s + b``. Online: W = I, b = 0, so
``Q(s) = s``. Target: W = diag(2, 0.5), b = 0. For s' = (1, 2):

* online Q(s') = (1, 2): the online net picks action 1;
* target Q(s') = (2, 1): max is 2 (action 0), the Double-DQN value is Q_target(s', 1) = 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from fedclient.learner.ddqn import DQNAgent, DQNConfig, ReplayBatch

ONLINE = {"output.weight": np.eye(2, dtype=np.float32), "output.bias": np.zeros(2, np.float32)}
TARGET = {
    "output.weight": np.diag([2.0, 0.5]).astype(np.float32),
    "output.bias": np.zeros(2, np.float32),
}
GAMMA = 0.5
LR = 0.01


def _agent(**overrides: Any) -> DQNAgent:
    values: dict[str, Any] = {
        "hidden_sizes": (),
        "gamma": GAMMA,
        "learning_rate": LR,
        "batch_size": 2,
        "burn_in": 2,
        "max_grad_norm": None,
    }
    agent = DQNAgent((2,), 2, DQNConfig(**(values | overrides)))
    agent.set_weights(TARGET, sync_target=True)
    agent.set_weights(ONLINE, sync_target=False)
    return agent


def _batch(terminated: tuple[float, float] = (0.0, 1.0)) -> ReplayBatch:
    """t1: s=(1,0), a=0, r=1 -> Q=1.   t2: s=(0,3), a=1, r=-1 -> Q=3.   Both s'=(1,2)."""
    return ReplayBatch(
        obs=np.array([[1.0, 0.0], [0.0, 3.0]], dtype=np.float32),
        actions=np.array([0, 1], dtype=np.int64),
        rewards=np.array([1.0, -1.0], dtype=np.float32),
        next_obs=np.array([[1.0, 2.0], [1.0, 2.0]], dtype=np.float32),
        terminated=np.array(terminated, dtype=np.float32),
    )


def test_double_dqn_target_values_the_online_choice_with_the_target_net() -> None:
    targets = _agent().td_target(_batch(terminated=(0.0, 0.0)))
    # r + gamma * Q_target(s', argmax Q_online(s')) = r + 0.5 * 1
    assert targets.tolist() == [1.5, -0.5]


def test_plain_dqn_target_takes_the_target_nets_max() -> None:
    targets = _agent(double_dqn=False).td_target(_batch(terminated=(0.0, 0.0)))
    assert targets.tolist() == [2.0, 0.0]  # r + 0.5 * 2


@pytest.mark.parametrize("double_dqn", [True, False])
def test_terminal_transitions_do_not_bootstrap(double_dqn: bool) -> None:
    targets = _agent(double_dqn=double_dqn).td_target(_batch(terminated=(1.0, 1.0)))
    assert targets.tolist() == [1.0, -1.0]


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({}, ((1 - 1.5) ** 2 + (3 + 1) ** 2) / 2),  # MSE, Double DQN: 8.125
        ({"double_dqn": False}, ((1 - 2.0) ** 2 + (3 + 1) ** 2) / 2),  # MSE, DQN: 8.5
        ({"loss": "huber"}, (0.5 * 0.5**2 + (4 - 0.5)) / 2),  # smooth L1: 1.8125
    ],
)
def test_loss_on_the_hand_example(overrides: dict[str, Any], expected: float) -> None:
    assert _agent(**overrides).loss(_batch()).item() == pytest.approx(expected, abs=1e-6)


def _grads(agent: DQNAgent, batch: ReplayBatch) -> dict[str, np.ndarray]:
    agent.optimizer.zero_grad()
    agent.loss(batch).backward()  # type: ignore[no-untyped-call]
    return {n: p.grad.numpy().copy() for n, p in agent.online.named_parameters()}  # type: ignore[union-attr]


# dL/dQ = (Q - y) for MSE over a batch of 2: t1: 1 - 1.5 = -0.5, t2: 3 - (-1) = 4.
# dL/dW[a] = dL/dQ * s: W[0] = -0.5 * (1, 0), W[1] = 4 * (0, 3); dL/db = (-0.5, 4).
HAND_GRAD_W = np.array([[-0.5, 0.0], [0.0, 12.0]], dtype=np.float32)
HAND_GRAD_B = np.array([-0.5, 4.0], dtype=np.float32)


def test_gradient_matches_hand_computation() -> None:
    grads = _grads(_agent(), _batch())
    np.testing.assert_allclose(grads["output.weight"], HAND_GRAD_W, atol=1e-6)
    np.testing.assert_allclose(grads["output.bias"], HAND_GRAD_B, atol=1e-6)


def test_update_takes_one_adam_step_on_the_online_net_only() -> None:
    agent = _agent()
    loss = agent.update(_batch())
    assert loss.item() == pytest.approx(8.125)
    # Adam's first step moves every coordinate by lr * g / (|g| + eps), i.e. lr * sign(g).
    expected_w = ONLINE["output.weight"] - LR * np.sign(HAND_GRAD_W)
    expected_b = ONLINE["output.bias"] - LR * np.sign(HAND_GRAD_B)
    weights = agent.get_weights()
    np.testing.assert_allclose(weights["output.weight"], expected_w, atol=1e-6)
    np.testing.assert_allclose(weights["output.bias"], expected_b, atol=1e-6)
    np.testing.assert_array_equal(
        agent.target.get_parameter("output.weight").detach().numpy(), TARGET["output.weight"]
    )
    assert agent.updates == 1


def test_gradient_clipping_scales_to_the_max_norm_keeping_direction() -> None:
    agent = _agent(max_grad_norm=1.0)
    agent.update(_batch())
    clipped_w = agent.online.get_parameter("output.weight").grad.numpy()  # type: ignore[union-attr]
    clipped_b = agent.online.get_parameter("output.bias").grad.numpy()  # type: ignore[union-attr]
    norm = math.sqrt(float((HAND_GRAD_W**2).sum() + (HAND_GRAD_B**2).sum()))
    np.testing.assert_allclose(clipped_w, HAND_GRAD_W / norm, atol=1e-5)
    np.testing.assert_allclose(clipped_b, HAND_GRAD_B / norm, atol=1e-5)


def test_fedprox_adds_mu_times_the_distance_to_the_anchor() -> None:
    agent = _agent()
    anchor = {"output.weight": np.zeros((2, 2), np.float32), "output.bias": np.ones(2, np.float32)}
    agent.set_proximal_anchor(anchor, mu=2.0)
    # mu/2 * ||w - a||^2 = 1 * (1 + 1 + 1 + 1): W = I against 0, b = 0 against 1.
    assert agent.loss(_batch()).item() == pytest.approx(8.125 + 4.0)
    grads = _grads(agent, _batch())
    np.testing.assert_allclose(grads["output.weight"], HAND_GRAD_W + 2.0 * np.eye(2), atol=1e-6)
    np.testing.assert_allclose(grads["output.bias"], HAND_GRAD_B - 2.0, atol=1e-6)
    agent.set_proximal_anchor(None)
    assert agent.loss(_batch()).item() == pytest.approx(8.125)


def test_fedprox_rejects_a_bad_mu_or_anchor() -> None:
    agent = _agent()
    with pytest.raises(ValueError, match="mu"):
        agent.set_proximal_anchor(ONLINE, mu=-1.0)
    with pytest.raises(ValueError, match="missing"):
        agent.set_proximal_anchor({"output.weight": ONLINE["output.weight"]}, mu=1.0)


def test_polyak_sync_mixes_and_hard_sync_copies() -> None:
    agent = _agent()
    agent.sync_target(tau=0.25)
    mixed = 0.25 * ONLINE["output.weight"] + 0.75 * TARGET["output.weight"]
    np.testing.assert_allclose(
        agent.target.get_parameter("output.weight").detach().numpy(), mixed, atol=1e-7
    )
    agent.sync_target(tau=1.0)
    assert torch.equal(
        agent.target.get_parameter("output.weight"), agent.online.get_parameter("output.weight")
    )


def test_observe_learns_after_burn_in_every_learn_every_steps_and_syncs_the_target() -> None:
    agent = _agent(burn_in=4, learn_every=2, target_sync_every=5)
    obs = np.array([1.0, 0.0], dtype=np.float32)
    updates = []
    for _ in range(6):
        agent.observe(obs, 0, 1.0, obs, terminated=False)
        updates.append(agent.updates)
        if agent.steps == 4:
            assert not torch.equal(
                agent.target.get_parameter("output.weight"),
                agent.online.get_parameter("output.weight"),
            )
        if agent.steps == 5:
            assert torch.equal(
                agent.target.get_parameter("output.weight"),
                agent.online.get_parameter("output.weight"),
            )
    assert updates == [0, 0, 0, 1, 1, 2]
    assert agent.last_loss is not None


def test_acting_explores_with_probability_epsilon_else_takes_the_argmax() -> None:
    greedy = _agent(epsilon_start=0.0, epsilon_end=0.0)
    # Q(s) = s: the larger coordinate wins.
    assert [greedy.act(np.array(s, np.float32)) for s in ([1, 0], [0, 1])] == [0, 1]
    explorer = _agent(epsilon_start=1.0, epsilon_end=1.0)
    counts = np.bincount([explorer.act(np.array([1.0, 0.0])) for _ in range(1_000)], minlength=2)
    assert counts.min() > 400  # uniform over both actions despite the argmax being 0
    assert explorer.act(np.array([0.0, 1.0]), greedy=True) == 1


def test_multidimensional_box_observations_are_flattened() -> None:
    config = DQNConfig(hidden_sizes=(8,), batch_size=4, burn_in=4, learn_every=1)
    agent = DQNAgent((2, 3), 4, config)
    obs = np.arange(6, dtype=np.float32).reshape(2, 3)
    for _ in range(6):
        agent.observe(obs, agent.act(obs), 1.0, obs, terminated=False)
    assert agent.updates == 3
    assert agent.get_weights()["hidden1.weight"].shape == (8, 6)
