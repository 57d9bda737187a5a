"""The train / evaluate loops on the deterministic Corridor env (see conftest.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fedclient.learner import EpisodeRecord, mean_return, success_rate
from fedclient.learner.ddqn import DQNAgent, DQNConfig, evaluate, train
from fedclient.task import TimeLimit

CONFIG = DQNConfig(hidden_sizes=(16,), batch_size=8, burn_in=8, learn_every=1, seed=0)
SCRIPTED = DQNConfig(
    hidden_sizes=(16,), batch_size=8, burn_in=1_000, epsilon_start=0.0, epsilon_end=0.0
)
"""Never explores and never learns before 1,000 steps: the policy is whatever ``_always`` set."""


def _always(action: int, agent: DQNAgent) -> DQNAgent:
    """Make the agent's greedy action ``action`` everywhere by setting the output bias."""
    weights = agent.get_weights()
    weights["output.weight"][:] = 0.0
    weights["output.bias"][:] = [1.0, 0.0] if action == 0 else [0.0, 1.0]
    agent.set_weights(weights)
    return agent


def test_goal_and_timeout_episodes_are_recorded_and_stored_correctly(corridor: Any) -> None:
    # The agent walks right (goal in 4 steps), then, forced left, times out.
    agent = _always(1, DQNAgent.for_env(corridor, SCRIPTED))
    [goal] = train(corridor, agent, episodes=1)
    _always(0, agent)
    [timeout] = train(corridor, agent, episodes=1)

    assert (goal.steps, goal.terminated, goal.truncated, goal.outcome) == (4, True, False, "goal")
    assert goal.total_return == pytest.approx(1.0 - 3 * 0.01)
    assert (timeout.steps, timeout.terminated, timeout.truncated) == (20, False, True)
    assert (timeout.outcome, goal.is_success, timeout.is_success) == ("timeout", True, False)
    assert (goal.episode, timeout.episode) == (1, 2)
    # Only the goal transition is terminal; the time-limit truncation still bootstraps.
    terminated = agent.replay.state_dict()["terminated"]
    assert terminated.tolist() == [0.0, 0.0, 0.0, 1.0] + [0.0] * 20
    assert agent.steps == 24 and agent.episodes == 2


def test_step_budget_ends_the_last_episode_as_truncated(corridor: Any) -> None:
    agent = _always(0, DQNAgent.for_env(corridor, SCRIPTED))
    records = train(corridor, agent, steps=45)
    assert [r.steps for r in records] == [20, 20, 5]
    assert records[-1].truncated and records[-1].outcome is None
    assert agent.steps == 45 and agent.episodes == 3


def test_episodes_and_steps_together_stop_at_whichever_comes_first(corridor: Any) -> None:
    agent = DQNAgent.for_env(corridor, CONFIG)
    assert len(train(corridor, agent, episodes=2, steps=10_000)) == 2
    assert sum(r.steps for r in train(corridor, agent, episodes=100, steps=30)) == 30


def test_the_environments_time_limit_caps_each_episode(corridor: Any) -> None:
    # the one episode limit is a TimeLimit around the environment; the loop adds none
    agent = _always(0, DQNAgent.for_env(corridor, SCRIPTED))
    records = train(TimeLimit(corridor, 7), agent, episodes=2)
    assert [(r.steps, r.terminated, r.truncated, r.outcome, r.is_success) for r in records] == [
        (7, False, True, None, None)
    ] * 2
    # a truncation is not terminal: the time-limited transitions all bootstrap
    assert agent.replay.state_dict()["terminated"].tolist() == [0.0] * 14


def test_callback_sees_every_record_and_the_history(corridor: Any) -> None:
    seen: list[tuple[int, int]] = []

    def on_episode(record: EpisodeRecord, history: Any) -> None:
        assert history[-1] is record
        seen.append((record.episode, len(history)))

    train(corridor, DQNAgent.for_env(corridor, CONFIG), episodes=3, on_episode=on_episode)
    assert seen == [(1, 1), (2, 2), (3, 3)]


def test_train_needs_a_budget_and_rejects_bad_ones(corridor: Any) -> None:
    agent = DQNAgent.for_env(corridor, CONFIG)
    with pytest.raises(ValueError, match="episodes or steps"):
        train(corridor, agent)
    with pytest.raises(ValueError, match="steps"):
        train(corridor, agent, steps=0)
    with pytest.raises(ValueError, match="episodes"):
        evaluate(corridor, agent, 0)


def test_evaluate_is_greedy_and_changes_nothing(corridor: Any) -> None:
    agent = DQNAgent.for_env(corridor, CONFIG)  # epsilon 1.0: training would act randomly
    train(corridor, agent, episodes=3)
    _always(1, agent)
    before = (agent.steps, agent.episodes, agent.updates, agent.rng.bit_generator.state)
    weights = agent.get_weights()
    records = evaluate(corridor, agent, 3)
    assert [(r.episode, r.steps, r.outcome, r.stats["epsilon"]) for r in records] == [
        (0, 4, "goal", 0.0),
        (1, 4, "goal", 0.0),
        (2, 4, "goal", 0.0),
    ]
    assert (agent.steps, agent.episodes, agent.updates, agent.rng.bit_generator.state) == before
    assert all(np.array_equal(weights[n], w) for n, w in agent.get_weights().items())


def _record(total: float, outcome: str | None, is_success: bool | None = None) -> EpisodeRecord:
    return EpisodeRecord(
        episode=0,
        total_return=total,
        steps=1,
        terminated=True,
        truncated=False,
        outcome=outcome,
        is_success=is_success,
    )


def test_summaries() -> None:
    records = [_record(1.0, "goal"), _record(-1.0, "collision"), _record(3.0, "goal")]
    assert mean_return(records) == 1.0
    assert success_rate(records) == pytest.approx(2 / 3)
    assert success_rate([_record(1.0, None)]) == 0.0  # nothing reported: no success
    assert success_rate([_record(1.0, None, True), _record(1.0, None, False)]) == 0.5
    assert mean_return([]) == 0.0 and success_rate([]) == 0.0


def test_evaluation_epsilon_explores_with_its_own_rng(corridor: Any) -> None:
    agent = _always(0, DQNAgent.for_env(corridor, SCRIPTED))  # greedy: walks into the wall
    state = agent.rng.bit_generator.state
    assert success_rate(evaluate(corridor, agent, 5)) == 0.0
    records = evaluate(corridor, agent, 20, epsilon=1.0, seed=5)
    assert success_rate(records) > 0.2  # a random walk reaches the goal ~60% of runs
    assert all(r.stats["epsilon"] == 1.0 for r in records)
    assert agent.rng.bit_generator.state == state
    again = evaluate(corridor, agent, 20, epsilon=1.0, seed=5)
    assert [r.steps for r in again] == [r.steps for r in records]
    with pytest.raises(ValueError, match="epsilon"):
        evaluate(corridor, agent, 1, epsilon=1.5)


def test_each_record_carries_the_mean_loss_and_q_of_its_gradient_steps(corridor: Any) -> None:
    agent = DQNAgent.for_env(corridor, DQNConfig(**{**CONFIG.to_dict(), "burn_in": 30}))
    seen: list[tuple[float, float]] = []
    update = agent.update

    def spy(batch: Any) -> Any:
        loss = update(batch)
        assert agent._q is not None
        seen.append((float(loss), float(agent._q)))
        return loss

    agent.update = spy  # type: ignore[method-assign]
    records = []
    for _ in range(4):
        seen.clear()
        [record] = train(corridor, agent, episodes=1)
        records.append((record, list(seen)))
    assert "loss" not in records[0][0].stats  # 20 steps: still burning in
    learnt = [(r, s) for r, s in records if s]
    assert learnt, "no episode learnt"
    for record, steps in learnt:
        assert record.stats["loss"] == pytest.approx(np.mean([s[0] for s in steps]), rel=1e-5)
        assert record.stats["q"] == pytest.approx(np.mean([s[1] for s in steps]), rel=1e-5)
