"""Local training and greedy evaluation loops over any Gymnasium environment.

Both return one ``EpisodeRecord`` per episode. An env may report how an episode ended in
``info["outcome"]`` (e.g. "goal", "collision", "timeout") and/or in Gymnasium's conventional
``info["is_success"]``; the record carries both through and ``success_rate`` counts successes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fedclient.learner.agent import DQNAgent


@dataclass(frozen=True, kw_only=True)
class EpisodeRecord:
    """What happened in one episode."""

    episode: int
    """The agent's episode counter after this episode (training) or the 0-based index of this
    evaluation episode."""
    total_return: float
    """Sum of the rewards (undiscounted)."""
    steps: int
    """Environment steps taken."""
    terminated: bool
    """The episode reached a terminal state of the task."""
    truncated: bool
    """The episode was cut short: by the env's time limit, by ``max_steps`` or by the end of a
    ``steps`` budget."""
    outcome: str | None
    """``info.get("outcome")`` of the last step, if the env reports one (None when only
    ``max_steps`` or the ``steps`` budget ended the episode and the env said nothing)."""
    is_success: bool | None
    """``info.get("is_success")`` of the last step (Gymnasium's convention), if reported."""
    epsilon: float
    """Exploration rate the episode ended with (in evaluation: the ``epsilon`` it used)."""


EpisodeCallback = Callable[[EpisodeRecord, Sequence[EpisodeRecord]], None]
"""Called after every episode with its record and all records of this call so far."""


def train(
    env: Any,
    agent: DQNAgent,
    *,
    episodes: int | None = None,
    steps: int | None = None,
    max_steps: int | None = None,
    seed: int | None = None,
    on_episode: EpisodeCallback | None = None,
) -> list[EpisodeRecord]:
    """Train ``agent`` on ``env`` for ``episodes`` episodes and/or ``steps`` steps (whichever
    ends first; at least one is required).

    ``max_steps`` caps every episode (counted as truncation). An episode cut by the ``steps``
    budget is recorded as truncated and counted by the agent as ended. ``seed`` seeds the first
    ``reset`` only, as Gymnasium recommends.
    """
    if episodes is None and steps is None:
        raise ValueError("train needs episodes or steps (or both)")
    _check_positive("episodes", episodes)
    _check_positive("steps", steps)
    _check_positive("max_steps", max_steps)
    records: list[EpisodeRecord] = []
    budget = steps
    while (episodes is None or len(records) < episodes) and (budget is None or budget > 0):
        limit = _min_limit(max_steps, budget)
        record = _run_episode(env, agent.act, learner=agent, max_steps=limit, seed=seed)
        seed = None
        records.append(record)
        if budget is not None:
            budget -= record.steps
        if on_episode is not None:
            on_episode(record, records)
    return records


def evaluate(
    env: Any,
    agent: DQNAgent,
    episodes: int,
    max_steps: int | None = None,
    *,
    epsilon: float = 0.0,
    seed: int | None = None,
    on_episode: EpisodeCallback | None = None,
) -> list[EpisodeRecord]:
    """Run ``episodes`` episodes without learning; the agent's state is not changed.

    The policy is greedy, or epsilon-greedy with its own RNG (seeded by ``seed``) when
    ``epsilon > 0``: the DQN literature evaluates at 0.05 so that a deterministic policy cannot
    stall in a loop of ties for the whole episode.
    """
    _check_positive("episodes", episodes)
    _check_positive("max_steps", max_steps)
    if isinstance(epsilon, bool) or not isinstance(epsilon, int | float) or not 0 <= epsilon <= 1:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    rng = np.random.default_rng(seed)

    def act(obs: Any) -> int:
        if epsilon > 0 and rng.random() < epsilon:
            return int(rng.integers(agent.n_actions))
        return agent.act(obs, greedy=True)

    records: list[EpisodeRecord] = []
    for _ in range(episodes):
        record = _run_episode(env, act, learner=None, max_steps=max_steps, seed=seed)
        record = dataclasses.replace(record, episode=len(records), epsilon=float(epsilon))
        seed = None
        records.append(record)
        if on_episode is not None:
            on_episode(record, records)
    return records


def mean_return(records: Sequence[EpisodeRecord]) -> float:
    """Average undiscounted return (0.0 for no records)."""
    return sum(r.total_return for r in records) / len(records) if records else 0.0


def success_rate(records: Sequence[EpisodeRecord], success: str = "goal") -> float | None:
    """Fraction of records whose outcome is ``success`` or whose ``is_success`` is True;
    None if the env reported neither for any record."""
    if not records or all(r.outcome is None and r.is_success is None for r in records):
        return None
    return sum(r.outcome == success or r.is_success is True for r in records) / len(records)


def _run_episode(
    env: Any,
    act: Callable[[Any], int],
    *,
    learner: DQNAgent | None,
    max_steps: int | None,
    seed: int | None,
) -> EpisodeRecord:
    """One episode with policy ``act``; ``learner`` (if any) observes every step."""
    obs, info = env.reset(seed=seed)
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        total += float(reward)
        if learner is not None:
            learner.observe(obs, action, float(reward), next_obs, bool(terminated))
        obs = next_obs
        if max_steps is not None and steps >= max_steps and not terminated:
            truncated = True
    if learner is not None:
        learner.end_episode()
    return EpisodeRecord(
        episode=0 if learner is None else learner.episodes,
        total_return=total,
        steps=steps,
        terminated=bool(terminated),
        truncated=bool(truncated),
        outcome=info.get("outcome"),
        is_success=None if "is_success" not in info else bool(info["is_success"]),
        epsilon=0.0 if learner is None else learner.epsilon,
    )


def _min_limit(a: int | None, b: int | None) -> int | None:
    if a is None or b is None:
        return a if b is None else b
    return min(a, b)


def _check_positive(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
