"""The DDQN's training and greedy evaluation loops over any Gymnasium environment.

Both return one ``EpisodeRecord`` per episode (``stats``: the epsilon the episode ended with and,
once learning has started, the mean loss and mean Q(s, a) of its gradient steps; in evaluation
the epsilon it used); :func:`fedclient.learner.episodes.play` runs the episodes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fedclient.learner.base import Env, EpisodeCallback, EpisodeRecord, check_budget, check_positive
from fedclient.learner.ddqn.agent import DQNAgent
from fedclient.learner.episodes import Transition, play


def train(
    env: Env,
    agent: DQNAgent,
    *,
    episodes: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    on_episode: EpisodeCallback | None = None,
) -> list[EpisodeRecord]:
    """Train ``agent`` on ``env`` for ``episodes`` episodes and/or ``steps`` steps (whichever
    ends first; at least one is required).

    An episode cut by the ``steps`` budget is recorded as truncated and counted by the agent as
    ended. ``seed`` seeds the first ``reset`` only, as Gymnasium recommends.
    """
    check_budget(episodes, steps)

    def observe(t: Transition) -> None:
        agent.observe(t.obs, t.action, t.reward, t.next_obs, t.terminated)

    def end_episode() -> dict[str, float]:
        agent.end_episode()
        return {"epsilon": agent.epsilon, **agent.episode_figures()}

    return play(
        env,
        agent.act,
        episodes=episodes,
        steps=steps,
        seed=seed,
        observe=observe,
        end_episode=end_episode,
        first_episode=agent.episodes + 1,
        on_episode=on_episode,
    )


def evaluate(
    env: Env,
    agent: DQNAgent,
    episodes: int,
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
    check_positive("episodes", episodes)
    if isinstance(epsilon, bool) or not isinstance(epsilon, int | float) or not 0 <= epsilon <= 1:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    rng = np.random.default_rng(seed)

    def act(obs: Any) -> int:
        if epsilon > 0 and rng.random() < epsilon:
            return int(rng.integers(agent.n_actions))
        return agent.act(obs, greedy=True)

    return play(
        env,
        act,
        episodes=episodes,
        seed=seed,
        end_episode=lambda: {"epsilon": float(epsilon)},
        on_episode=on_episode,
    )
