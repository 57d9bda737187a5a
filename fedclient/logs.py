"""The robot's JSON-lines logs: one line per training episode, one per evaluation episode.

``train.jsonl``: ``round`` (0 for local training), ``episode``, ``return``, ``steps``,
``outcome`` (None when the environment said nothing), then the learner's own figures (the DDQN:
``epsilon``). ``eval.jsonl``: ``agent``, ``episode``, ``reward``, ``steps``, ``outcome`` (an
episode without one ended at a limit: ``"timeout"``).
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
            "outcome": r.outcome,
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
