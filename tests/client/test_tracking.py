"""Training metrics: ``train.jsonl`` lines and TensorBoard scalars per episode, resuming
without doubled curves, a clear error without the tensorboard package; progress lines."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from tb_helpers import scalars

from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.learner.base import EpisodeRecord
from fedclient.local import train_local
from fedclient.progress import Progress, ProgressUpdate
from fedclient.tracking import TrainingLog
from fedrl.tensorboard import ScalarWriter

LEARNERS = {
    "ddqn": ({"type": "ddqn", "hidden_sizes": [16], "burn_in": 32, "batch_size": 16},
             {"epsilon", "loss", "q"}),
    "ppo": ({"type": "ppo", "hidden_sizes": [16], "rollout_steps": 64},
            {"value", "entropy", "loss", "policy_loss", "value_loss", "approx_kl",
             "clip_fraction", "explained_variance"}),
}  # fmt: skip
COMMON = {"return", "steps", "success", "seconds", "steps_per_s"}


@pytest.mark.parametrize("learner", list(LEARNERS))
def test_every_episode_reaches_train_jsonl_and_tensorboard(tmp_path: Path, learner: str) -> None:
    options, figures = LEARNERS[learner]
    cfg = parse_robot_config(
        {
            "robot": {"id": "tb", "seed": 2, "tensorboard": str(tmp_path / "tb")},
            "train": {"max_episode_steps": 40, "progress_every": 1000},
            "learner": options,
        }
    )
    env = make_env(cfg)
    try:
        summary = train_local(cfg, tmp_path, env=env, episodes=6, steps=None, eval_episodes=2)
    finally:
        env.close()
    rows = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and all(set(r) >= COMMON for r in rows)
    assert figures <= set(rows[-1])  # the last episode has learnt
    assert all(r["success"] == (r["outcome"] == "goal") for r in rows)
    board = scalars(tmp_path / "tb")
    steps = [s for s, _ in board["train/return"]]
    assert steps == [sum(r["steps"] for r in rows[: i + 1]) for i in range(6)]  # x: env steps
    assert [v for _, v in board["train/return"]] == pytest.approx([r["return"] for r in rows])
    assert {f"train/{k}" for k in figures | COMMON} <= set(board)
    [(step, rate)] = board["eval/success_rate"]
    assert step == steps[-1] and rate == pytest.approx(summary["success_rate"])


def test_a_resumed_run_continues_at_its_logged_steps_and_drops_the_lost_tail(
    tmp_path: Path,
) -> None:
    record = EpisodeRecord(
        episode=1, total_return=1.0, steps=10, terminated=True, truncated=False,
        outcome="goal", is_success=True, seconds=0.5,
    )  # fmt: skip
    log = TrainingLog(tmp_path, tmp_path / "tb", fresh=True)
    for _ in range(3):
        log.on_episode(record, round_=1)  # 3 episodes of round 1 logged to TensorBoard ...
    log.append([record], round_=1)  # ... but only one committed before the crash
    log.close()
    resumed = TrainingLog(tmp_path, tmp_path / "tb", fresh=False)
    assert resumed.steps == 10
    resumed.on_episode(record, round_=2)
    resumed.close()
    board = scalars(tmp_path / "tb")
    assert board["train/return"] == [(10, 1.0), (20, 1.0)]  # the lost steps 20, 30 are gone
    assert board["train/round"] == [(10, 1.0), (20, 2.0)]
    assert TrainingLog(tmp_path, None, fresh=True).steps == 0  # a fresh run starts over
    assert not (tmp_path / "train.jsonl").exists()


def test_without_tensorboard_the_error_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # importing it now fails
    monkeypatch.delitem(sys.modules, "tensorboard.compat.proto", raising=False)
    with pytest.raises(ValueError, match=r"pip install 'fedrl\[tensorboard\]'"):
        ScalarWriter(tmp_path)


def _record(i: int, goal: bool) -> EpisodeRecord:
    return EpisodeRecord(
        episode=i, total_return=float(i), steps=5, terminated=goal, truncated=not goal,
        outcome="goal" if goal else "timeout", is_success=goal, stats={"epsilon": 0.5},
    )  # fmt: skip


def test_progress_off_a_terminal_is_sparse_lines_and_tells_its_observer() -> None:
    stream = io.StringIO()
    seen: list[ProgressUpdate] = []
    progress = Progress("r1", 10, every=4, stream=stream, round_=2, observer=seen.append)
    for i in range(10):
        progress.on_episode(_record(i, goal=i % 2 == 0), [])
    progress.close()
    lines = stream.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == ["episode=4/10", "episode=8/10", "episode=10/10"]
    assert "success=0.500" in lines[-1] and "epsilon=0.500" in lines[-1]
    assert [u.done for u in seen] == list(range(1, 11)) and seen[-1].round == 2
    assert seen[-1].figures["mean_return"] == pytest.approx(4.5)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_on_a_terminal_is_a_bar_updated_in_place() -> None:
    stream: Any = _Terminal()
    progress = Progress("r1", 40, unit="step", stream=stream)
    for i in range(8):
        progress.on_episode(_record(i, goal=True), [])
    progress.close()
    text = stream.getvalue()
    assert "\r" in text and "40/40" in text and "success=1" in text
    assert text.count("\n") <= 1  # one line, rewritten
