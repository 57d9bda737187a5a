"""The ``fedclient`` command as a user runs it (subprocesses, real torch and PyBullet)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def fedclient(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fedclient.cli", *args],
        cwd=cwd,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _robot(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(
        '[robot]\nid = "cli-robot"\nseed = 3\nout = "out"\n'
        "[train]\nepisodes = 4\neval_episodes = 3\nmax_episode_steps = 50\n"
        "[learner]\nburn_in = 64\n" + extra
    )
    return path


def test_train_on_any_gymnasium_env_prints_mean_return_last(tmp_path: Path) -> None:
    result = fedclient(
        "train",
        "--env",
        "CartPole-v1",
        "--steps",
        "300",
        "--eval-episodes",
        "2",
        "--out",
        str(tmp_path / "cp"),
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    mean = float(result.stdout.strip().splitlines()[-1])
    rows = [json.loads(line) for line in (tmp_path / "cp" / "eval.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and mean == sum(r["reward"] for r in rows) / 2
    with np.load(tmp_path / "cp" / "model.npz") as model:  # the preset: PPO's defaults
        assert model["policy.hidden1.weight"].shape == (64, 4)
    card = json.loads((tmp_path / "cp" / "model.json").read_text())
    assert card["env"] == "CartPole-v1" and card["learner"]["type"] == "ppo"


@pytest.mark.parametrize(
    ("env_id", "budget"),
    [("MountainCar-v0", ("--steps", "300")), ("fedrl/Navigation-v0", ("--episodes", "1"))],
)
def test_train_env_presets_are_not_warned_of_hovering(
    tmp_path: Path, env_id: str, budget: tuple[str, str]
) -> None:
    # Execute: an id without a preset (PPO's defaults, gamma 0.99) and the navigation task's
    result = fedclient(
        *("train", "--env", env_id, *budget, "--eval-episodes", "1"),
        *("--out", str(tmp_path / "run")),
        cwd=tmp_path,
    )
    # Assert: the hovering check judges a navigation learner only, and the navigation
    # preset is a pair that reaches the goal (fedsim's gamma 0.95)
    assert result.returncode == 0, result.stderr
    assert "hovering near the target" not in result.stderr
    if env_id == "fedrl/Navigation-v0":
        card = json.loads((tmp_path / "run" / "model.json").read_text())
        assert card["learner"]["type"] == "ppo" and card["learner"]["gamma"] == 0.95


def test_train_env_takes_box_actions_and_another_learner(tmp_path: Path) -> None:
    box = fedclient(
        *("train", "--env", "Pendulum-v1", "--steps", "400", "--eval-episodes", "1"),
        *("--out", str(tmp_path / "pe")),
        cwd=tmp_path,
    )
    assert box.returncode == 0, box.stderr
    card = json.loads((tmp_path / "pe" / "model.json").read_text())
    assert card["action_space"]["type"] == "Box" and card["learner"]["gamma"] == 0.9  # preset
    rows = [json.loads(line) for line in (tmp_path / "pe" / "train.jsonl").read_text().splitlines()]
    assert sum(r["steps"] for r in rows) == 400
    assert {"entropy", "value", "steps_per_s"} <= set(rows[0])
    dqn = fedclient(
        *("train", "--env", "CartPole-v1", "--learner", "ddqn", "--steps", "200"),
        *("--eval-episodes", "1", "--out", str(tmp_path / "dq")),
        cwd=tmp_path,
    )
    assert dqn.returncode == 0, dqn.stderr
    with np.load(tmp_path / "dq" / "model.npz") as model:
        assert model["hidden1.weight"].shape == (128, 4)
    wrong = fedclient(
        "train", "--env", "Pendulum-v1", "--learner", "ddqn", "--steps", "10", cwd=tmp_path
    )
    assert wrong.returncode == 2 and "Discrete(n) from 0" in wrong.stderr


def test_train_then_eval_on_the_navigation_task(tmp_path: Path) -> None:
    config = _robot(tmp_path)
    trained = fedclient("train", "--config", str(config), cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr
    train_rows = (tmp_path / "out" / "train.jsonl").read_text().splitlines()
    assert len(train_rows) == 4
    evaluated = fedclient(
        "eval",
        "--config",
        str(config),
        "--model",
        str(tmp_path / "out" / "model.npz"),
        "--episodes",
        "5",
        "--out",
        str(tmp_path / "ev"),
        cwd=tmp_path,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    rows = [json.loads(line) for line in (tmp_path / "ev" / "eval.jsonl").read_text().splitlines()]
    summary = json.loads((tmp_path / "ev" / "eval_summary.json").read_text())
    assert len(rows) == 5
    assert {r["outcome"] for r in rows} <= {"goal", "collision", "timeout"}
    assert all(1 <= r["steps"] <= 50 for r in rows)
    rates = summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"]
    assert abs(rates - 1.0) < 1e-9
    assert float(evaluated.stdout.strip().splitlines()[-1]) == round(summary["mean_return"], 6)


def test_bad_config_exits_2_naming_the_key(tmp_path: Path) -> None:
    config = _robot(tmp_path, "[task]\nturn_sped = 1.0\n")
    result = fedclient("train", "--config", str(config), cwd=tmp_path)
    assert result.returncode == 2
    assert "turn_sped" in result.stderr and str(config) in result.stderr


def test_a_bad_bridge_option_names_the_file_and_section(tmp_path: Path) -> None:
    # (the [bridge] options are checked by the bridge when it is built)
    config = _robot(tmp_path, '[bridge]\ntype = "sim"\nlayuot = "maze"\n')
    result = fedclient("train", "--config", str(config), cwd=tmp_path)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()[-1]
    assert error.startswith(f"fedclient: error: {config}: [bridge]: ") and "'layuot'" in error
    assert result.stdout == ""


def test_unknown_bridge_names_what_is_missing(tmp_path: Path) -> None:
    config = _robot(tmp_path, '[bridge]\ntype = "ros2"\n')
    result = fedclient("train", "--config", str(config), cwd=tmp_path)
    assert result.returncode == 2
    assert "ros2" in result.stderr


def test_sigterm_stops_the_robot_cleanly(tmp_path: Path) -> None:
    # Prepare: a long local training run
    config = _robot(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fedclient.cli", "train", "--config", str(config), "--episodes",
         "5000"],
        cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()  # its first log line: the robot is up and training
        time.sleep(1.0)
        # Execute
        proc.terminate()
        _, rest = proc.communicate(timeout=60)
        err = first + rest
    finally:
        if proc.poll() is None:
            proc.kill()
    # Assert: the finally blocks ran (bridge closed) and the exit status says SIGTERM
    assert proc.returncode == 143, err[-2000:]
    assert "fedclient: terminated; the robot was stopped" in err
