"""Running episodes on a Gymnasium environment for any learner: budgets, records, callbacks.

:func:`play` steps a policy through episodes until a budget of episodes and/or steps is spent,
hands every transition to ``observe`` (a learner learns there) and returns one
:class:`~fedclient.learner.base.EpisodeRecord` per episode. Episode length is the environment's
business (its time limit truncates, Gymnasium's ``TimeLimit`` convention); the only cut made
here is the end of a ``steps`` budget, recorded as a truncation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from fedclient.learner.base import Env, EpisodeCallback, EpisodeRecord


@dataclass(frozen=True, slots=True)
class Transition:
    """One environment step, as ``observe`` receives it."""

    obs: Any
    action: Any
    reward: float
    next_obs: Any
    terminated: bool
    """The task ended (goal, crash): no value after ``next_obs``. Learners bootstrap through a
    truncation, so this is the flag to store, never ``truncated``."""
    truncated: bool


def play(
    env: Env,
    act: Callable[[Any], Any],
    *,
    episodes: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    observe: Callable[[Transition], None] | None = None,
    end_episode: Callable[[], Mapping[str, float]] | None = None,
    first_episode: int = 0,
    on_episode: EpisodeCallback | None = None,
) -> list[EpisodeRecord]:
    """Run ``act`` (observation -> action) until ``episodes`` episodes or ``steps`` steps are
    done (whichever first; None: no limit of that kind, but one must be given).

    ``seed`` seeds the first ``reset`` only, as Gymnasium recommends. ``end_episode`` is called
    after each episode and returns the learner's figures for its record (``stats``); records are
    numbered from ``first_episode``.
    """
    if episodes is None and steps is None:
        raise ValueError("play needs episodes or steps (or both)")
    records: list[EpisodeRecord] = []
    budget = steps
    while (episodes is None or len(records) < episodes) and (budget is None or budget > 0):
        started = time.perf_counter()
        ended = _episode(env, act, observe, seed, budget)
        seed = None
        stats = dict(end_episode()) if end_episode is not None else {}
        record = EpisodeRecord(
            **ended,
            episode=first_episode + len(records),
            stats=stats,
            seconds=time.perf_counter() - started,
        )
        records.append(record)
        if budget is not None:
            budget -= record.steps
        if on_episode is not None:
            on_episode(record, records)
    return records


def _episode(
    env: Env,
    act: Callable[[Any], Any],
    observe: Callable[[Transition], None] | None,
    seed: int | None,
    limit: int | None,
) -> dict[str, Any]:
    obs, info = env.reset(seed=seed)
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        total += float(reward)
        terminated, truncated = bool(terminated), bool(truncated)
        if limit is not None and steps >= limit and not (terminated or truncated):
            truncated = True  # the end of the step budget: the episode ends here, so the
            # task is told, as a time limit tells it (it halts the base, records "timeout")
            end = getattr(env.unwrapped, "truncate", None)
            if callable(end):
                info = {**info, **end()}
        if observe is not None:
            observe(Transition(obs, action, float(reward), next_obs, terminated, truncated))
        obs = next_obs
    return {
        "total_return": total,
        "steps": steps,
        "terminated": terminated,
        "truncated": truncated,
        "outcome": info.get("outcome"),
        "is_success": None if "is_success" not in info else bool(info["is_success"]),
    }
