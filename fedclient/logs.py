"""The robot's JSON-lines logs: one line per training episode, one per evaluation episode.

``train.jsonl``: ``round`` (0 for local training), ``episode``, ``return``, ``steps`` (the
episode's length), ``success``, ``outcome`` (None when the environment said nothing),
``seconds`` (wall time, learning included) and ``steps_per_s``, then the learner's own
figures (the DDQN: ``epsilon``, ``loss``, ``q``; PPO: ``value``, ``entropy``, ``loss``,
``policy_loss``, ``value_loss``, ``entropy_loss``, ``approx_kl``, ``clip_fraction``,
``explained_variance``). ``eval.jsonl``: ``agent``, ``episode``, ``reward``, ``steps``,
``outcome`` (an episode without one ended at a limit: ``"timeout"``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fedclient.learner.base import EpisodeRecord
from fedrl.outcomes import outcome_of


def append_jsonl(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Append ``rows`` to the JSON-lines file ``path`` (created with its directory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")


def train_rows(records: Sequence[EpisodeRecord], round_: int) -> list[dict[str, Any]]:
    """The ``train.jsonl`` lines of ``records``, trained in round ``round_``."""
    return [
        {
            "round": round_,
            "episode": r.episode,
            "return": r.total_return,
            "steps": r.steps,
            "success": r.succeeded,
            "outcome": r.outcome,
            "seconds": round(r.seconds, 6),
            "steps_per_s": round(r.steps / r.seconds, 3) if r.seconds > 0 else 0.0,
            **r.stats,
        }
        for r in records
    ]


def eval_rows(agent: str, records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    """The ``eval.jsonl`` lines of robot ``agent``'s evaluation ``records``."""
    return [
        {
            "agent": agent,
            "episode": r.episode,
            "reward": r.total_return,
            "steps": r.steps,
            "outcome": outcome_of(r.outcome),
        }
        for r in records
    ]
