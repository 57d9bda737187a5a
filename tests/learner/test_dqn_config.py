"""DQNConfig validation, presets, plain-data round trip and the two epsilon schedules."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from fedclient.learner.ddqn import DQNAgent, DQNConfig, epsilon_at


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hidden_sizes", (64, 0)),
        ("hidden_sizes", "64"),
        ("gamma", 1.5),
        ("gamma", "0.9"),
        ("gamma", float("nan")),
        ("learning_rate", 0.0),
        ("batch_size", 0),
        ("batch_size", 32.0),
        ("buffer_size", 16),
        ("burn_in", 8),
        ("learn_every", 0),
        ("target_sync_every", 0),
        ("tau", 0.0),
        ("tau", 1.5),
        ("double_dqn", 1),
        ("loss", "l1"),
        ("max_grad_norm", 0.0),
        ("epsilon_schedule", "exponential"),
        ("epsilon_start", 1.2),
        ("epsilon_end", 1.0),
        ("epsilon_decay", 0.0),
        ("epsilon_decay", 1.01),
        ("epsilon_decay_steps", 0),
        ("target_follows_global", None),
        ("seed", -1),
        ("seed", True),
    ],
)
def test_invalid_field_raises_value_error_naming_it(field: str, value: Any) -> None:
    overrides = {field: value}
    if field == "epsilon_end":
        overrides["epsilon_start"] = 0.5
    with pytest.raises(ValueError, match=rf"^{field} "):
        DQNConfig(**overrides)


def test_defaults_are_valid_and_differ_from_the_paper_where_documented() -> None:
    default, paper = DQNConfig(), DQNConfig.paper()
    assert default.hidden_sizes == paper.hidden_sizes == (128, 128, 64, 64, 32, 32)
    assert default.batch_size == paper.batch_size == 32
    assert default.burn_in < paper.burn_in
    assert default.target_sync_every < paper.target_sync_every
    # The per-episode decay reaches its floor within an 800-episode run; the paper's does not.
    assert epsilon_at(default, steps=0, episodes=800) == default.epsilon_end
    assert epsilon_at(paper, steps=0, episodes=800) > 0.5


def test_paper_preset_matches_the_authors_code() -> None:
    paper = DQNConfig.paper()
    assert (paper.gamma, paper.learning_rate) == (0.9, 1e-3)
    assert (paper.buffer_size, paper.burn_in, paper.learn_every) == (10_000, 10_000, 3)
    assert (paper.target_sync_every, paper.tau) == (10_000, 1.0)
    assert (paper.epsilon_schedule, paper.epsilon_decay, paper.epsilon_end) == (
        "episode",
        0.9992,
        0.1,
    )
    assert (paper.loss, paper.max_grad_norm, paper.double_dqn) == ("mse", None, True)
    assert DQNConfig.paper(gamma=0.99).gamma == 0.99


def test_config_is_frozen_and_keyword_only() -> None:
    config = DQNConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.gamma = 0.5  # type: ignore[misc]
    with pytest.raises(TypeError):
        DQNConfig((64,))  # type: ignore[call-arg]


def test_plain_data_round_trip_turns_lists_into_tuples() -> None:
    config = DQNConfig(hidden_sizes=(16, 8), gamma=0.95, max_grad_norm=None)
    data = config.to_dict()
    assert data["hidden_sizes"] == [16, 8]
    assert DQNConfig.from_mapping(data) == config


def test_from_mapping_rejects_unknown_keys_by_name() -> None:
    with pytest.raises(
        ValueError, match=r"DQNConfig: unknown option .gama.; known options: hidden"
    ):
        DQNConfig.from_mapping({"gama": 0.9})


def test_episode_schedule_multiplies_per_episode_down_to_the_floor() -> None:
    config = DQNConfig(epsilon_start=0.8, epsilon_decay=0.5, epsilon_end=0.1)
    values = [epsilon_at(config, steps=10_000, episodes=n) for n in range(5)]
    assert values == [0.8, 0.4, 0.2, 0.1, 0.1]
    assert epsilon_at(config, steps=0, episodes=2) == epsilon_at(config, steps=99, episodes=2)


def test_linear_schedule_ramps_per_step_then_holds() -> None:
    config = DQNConfig(
        epsilon_schedule="linear", epsilon_start=1.0, epsilon_end=0.2, epsilon_decay_steps=100
    )
    values = [epsilon_at(config, steps=s, episodes=7) for s in (0, 25, 50, 100, 1_000)]
    assert values == pytest.approx([1.0, 0.8, 0.6, 0.2, 0.2])
    assert epsilon_at(config, steps=25, episodes=0) == epsilon_at(config, steps=25, episodes=99)


def test_agent_epsilon_follows_its_counters() -> None:
    agent = DQNAgent((2,), 2, DQNConfig(epsilon_decay=0.5, epsilon_end=0.0, burn_in=32))
    assert agent.epsilon == 1.0
    agent.end_episode()
    agent.end_episode()
    assert agent.epsilon == 0.25
