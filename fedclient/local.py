"""``fedclient train``: learning without a server, then saving and evaluating the model."""

from __future__ import annotations

from pathlib import Path

from fedclient.config import RobotConfig
from fedclient.evaluation import run_evaluation
from fedclient.hooks import Hooks
from fedclient.learner import make_learner
from fedclient.learner.base import Env
from fedclient.logs import append_jsonl, train_rows
from fedclient.model_io import save_model
from fedclient.progress import Progress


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
    """Train a new learner on ``env``, save ``model.npz`` and ``train.jsonl``, evaluate it."""
    hooks = hooks or Hooks()
    learner = make_learner(cfg.learner_type, cfg.learner, env.observation_space, env.action_space)
    progress = Progress(cfg.robot.id, episodes, every=cfg.train.progress_every)
    (out / "train.jsonl").unlink(missing_ok=True)
    try:
        records = learner.train(
            hooks.training_env(env),
            episodes=episodes,
            steps=steps,
            seed=cfg.robot.seed,
            on_episode=progress.on_episode,
        )
    finally:
        progress.close()
    append_jsonl(out / "train.jsonl", train_rows(records, 0))
    save_model(out / "model.npz", learner.get_weights())
    return run_evaluation(cfg, learner, out, eval_episodes, env=env)
