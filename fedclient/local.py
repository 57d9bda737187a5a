"""``fedclient train``: learning without a server, then saving and evaluating the model."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from fedclient.config import RobotConfig
from fedclient.evaluation import run_evaluation
from fedclient.hooks import Hooks
from fedclient.learner import make_learner
from fedclient.learner.base import Env, EpisodeRecord
from fedclient.model_io import save_model, save_model_card
from fedclient.progress import Progress
from fedclient.tracking import TrainingLog


def train_local(
    cfg: RobotConfig,
    out: Path,
    *,
    env: Env,
    episodes: int | None,
    steps: int | None,
    eval_episodes: int,
    hooks: Hooks | None = None,
) -> dict[str, float]:
    """Train a new learner on ``env``, save ``model.npz`` (and its card, ``model.json``) and
    ``train.jsonl`` (and TensorBoard scalars if configured), evaluate it."""
    hooks = hooks or Hooks()
    learner = make_learner(cfg.learner_type, cfg.learner, env.observation_space, env.action_space)
    log = TrainingLog(out, cfg.tensorboard_dir, fresh=True)
    by_steps = episodes is None
    progress = Progress(
        cfg.robot.id,
        steps if by_steps else episodes,
        unit="step" if by_steps else "episode",
        every=cfg.train.progress_every,
        observer=hooks.progress,
    )

    def on_episode(record: EpisodeRecord, records: Sequence[EpisodeRecord]) -> None:
        progress.on_episode(record, records)
        log.on_episode(record)

    try:
        records = learner.train(
            hooks.training_env(env),
            episodes=episodes,
            steps=steps,
            seed=cfg.robot.seed,
            on_episode=on_episode,
        )
        progress.close()
        log.append(records)
        save_model(out / "model.npz", learner.get_weights())
        save_model_card(out / "model.json", cfg, env)
        return run_evaluation(cfg, learner, out, eval_episodes, env=env, log=log, hooks=hooks)
    finally:
        progress.close()
        log.close()
