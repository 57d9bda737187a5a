"""A robot's training metrics: ``train.jsonl`` and, when asked, TensorBoard scalars.

Every training episode gives one ``train.jsonl`` line (``fedclient.logs.train_rows``: return,
length, success, outcome, wall time and steps per second, and the learner's own figures: the
DDQN's epsilon, loss and mean Q, PPO's value, entropy, losses, KL and clip fraction). Lines are
appended when a round (or a local training run) ends, as the checkpoint commits it.

With a TensorBoard directory (``--tensorboard DIR`` or ``[robot] tensorboard``) the same
figures go to TensorBoard after every episode as ``train/<name>``, against the robot's total
environment steps (the x axis RL papers use), with ``federation/round`` and
``federation/model_version`` for a federated robot and ``eval/<name>`` for the final
evaluation. A resumed robot continues at the step count of its ``train.jsonl``, and tells
TensorBoard to drop what an interrupted round had logged past it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from fedclient.learner.base import EpisodeRecord
from fedclient.logs import append_jsonl, train_rows
from fedrl.tensorboard import ScalarWriter


class TrainingLog:
    """``train.jsonl`` under ``out`` (removed first when ``fresh``) and optional TensorBoard."""

    def __init__(self, out: Path, tensorboard: Path | None = None, *, fresh: bool) -> None:
        self.path = out / "train.jsonl"
        if fresh:
            self.path.unlink(missing_ok=True)
        self.steps = _logged_steps(self.path)
        self.writer = None
        if tensorboard is not None:
            # what a crashed round logged after the last committed episode is dropped
            self.writer = ScalarWriter(
                tensorboard, purge_step=self.steps + 1 if self.steps else None
            )

    def on_episode(self, record: EpisodeRecord, round_: int = 0) -> None:
        """An episode just ended: count its steps, send its figures to TensorBoard."""
        self.steps += record.steps
        if self.writer is None:
            return
        [row] = train_rows([record], round_)
        figures = {k: v for k, v in row.items() if k not in ("round", "outcome")}
        if round_:
            figures["round"] = round_
        self.writer.scalars(figures, self.steps, prefix="train/")

    def append(self, records: Sequence[EpisodeRecord], round_: int = 0) -> None:
        """Commit the lines of ``records`` (a finished or abandoned round) to ``train.jsonl``."""
        append_jsonl(self.path, train_rows(records, round_))
        if self.writer is not None:
            self.writer.flush()

    def federation(self, values: Mapping[str, float]) -> None:
        """The robot's place in the federation (``federation/<name>``) at the current step."""
        if self.writer is not None:
            self.writer.scalars(values, self.steps, prefix="federation/")

    def evaluation(self, summary: Mapping[str, float]) -> None:
        """The final evaluation's summary (``eval/<name>``) at the current step."""
        if self.writer is not None:
            self.writer.scalars(summary, self.steps, prefix="eval/")
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _logged_steps(path: Path) -> int:
    """Environment steps of the episodes already in ``train.jsonl`` (0 without the file)."""
    if not path.exists():
        return 0
    total = 0
    for line in path.read_text().splitlines():
        if line.strip():
            total += int(json.loads(line).get("steps", 0))
    return total
