"""Greedy evaluation of a robot's model: ``eval.jsonl``, ``eval_summary.json`` and the summary."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from fedclient.config import RobotConfig
from fedclient.envs import make_env
from fedclient.learner.base import Env, EpisodeRecord, Learner, mean_return, success_rate
from fedclient.logs import append_jsonl, eval_rows
from fedclient.progress import Progress
from fedrl.outcomes import COLLISION, TIMEOUT, outcome_of, rate

if TYPE_CHECKING:
    from fedclient.hooks import Hooks
    from fedclient.tracking import TrainingLog

EVAL_SEED_OFFSET = 1_000_003
"""Evaluation episodes are seeded away from training so the two never share a start."""


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Mean return and steps, and the rate of each outcome (goal / collision / timeout)."""
    ends = [(outcome_of(r.outcome), r.succeeded) for r in records]
    return {
        "episodes": float(len(records)),
        "mean_return": mean_return(records),
        "mean_steps": sum(r.steps for r in records) / max(len(records), 1),
        "success_rate": success_rate(records),
        "collision_rate": rate(o == COLLISION and not won for o, won in ends),
        "timeout_rate": rate(o == TIMEOUT and not won for o, won in ends),
    }


def run_evaluation(
    cfg: RobotConfig,
    learner: Learner,
    out: Path,
    episodes: int,
    env: Env | None = None,
    *,
    log: TrainingLog | None = None,
    hooks: Hooks | None = None,
) -> dict[str, float]:
    """Evaluate ``learner`` for ``episodes`` episodes (on ``env``, or the robot's own, built and
    closed here); writes eval.jsonl and eval_summary.json under ``out`` (and the summary to
    ``log``'s TensorBoard); returns the summary."""
    own = env is None
    progress = Progress(
        cfg.robot.id,
        episodes,
        phase="eval",
        every=cfg.train.progress_every,
        observer=hooks.progress if hooks is not None else None,
    )
    try:
        env = make_env(cfg) if env is None else env
        try:
            records = learner.evaluate(
                env,
                episodes,
                seed=cfg.robot.seed + EVAL_SEED_OFFSET,
                on_episode=progress.on_episode,
            )
        finally:  # (the robot first: nothing that fails after may leave it driving)
            if own:
                env.close()
    finally:
        progress.close()
    (out / "eval.jsonl").unlink(missing_ok=True)
    append_jsonl(out / "eval.jsonl", eval_rows(cfg.robot.id, records))
    summary = summarize(records)
    (out / "eval_summary.json").write_text(json.dumps({"agent": cfg.robot.id, **summary}, indent=2))
    if log is not None:
        log.evaluation(summary)
    return summary
