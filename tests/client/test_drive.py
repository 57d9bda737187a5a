"""``fedclient drive``: an exported ONNX policy runs a robot without torch, through its bridge
and the task (the same safety layer as training), and acts exactly as the torch policy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from isolation import blocking_site, requirements

from fedclient.config import load_robot_config
from fedclient.drive import DRIVE_SEED_OFFSET
from fedclient.envs import make_env
from fedclient.export import export
from fedclient.learner import make_learner
from fedclient.model_io import save_model, save_model_card

NOT_ON_A_ROBOT_COMPUTER = ("torch", "tensorboard", "matplotlib", "onnx")
"""What ``fedclient drive`` must run without (``onnx`` too: onnxruntime reads the file)."""


def _robot(tmp_path: Path, **task: Any) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    robot = tmp_path / "robot.toml"
    lines = [
        '[robot]\nid = "driver"\nseed = 3\nout = "out"\n',
        "[train]\nmax_episode_steps = 40\neval_episodes = 4\n",
        '[learner]\ntype = "ppo"\nhidden_sizes = [16]\n',
        "[task]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in task.items()),
    ]
    robot.write_text("".join(lines))
    return robot


def _policy(robot: Path) -> tuple[Path, Any]:
    """A (randomly perturbed) PPO model of ``robot`` exported to ONNX, and its learner."""
    cfg = load_robot_config(robot)
    env = make_env(cfg)
    try:
        learner = make_learner("ppo", cfg.learner, env.observation_space, env.action_space)
        rng = np.random.default_rng(1)
        weights = {k: v + rng.normal(0, 0.5, v.shape).astype(np.float32)
                   for k, v in learner.get_weights().items()}  # fmt: skip
        weights["obs_norm.var"] = np.abs(weights["obs_norm.var"]) + np.float32(0.5)
        learner.set_weights(weights)
        out = cfg.out_dir
        out.mkdir(parents=True, exist_ok=True)
        save_model(out / "model.npz", learner.get_weights())
        save_model_card(out / "model.json", cfg, env)
    finally:
        env.close()
    return export(out / "model.npz", "onnx"), learner


def test_the_drive_extra_installs_no_torch() -> None:
    drive = requirements("drive")
    assert "onnxruntime" in drive and "gymnasium" in drive
    assert not drive & {"torch", "onnx", "tensorboard", "matplotlib"}


@pytest.mark.parametrize("actions", ["discrete", "continuous"])
def test_drive_runs_where_torch_cannot_be_imported(tmp_path: Path, actions: str) -> None:
    robot = _robot(tmp_path, actions=actions)
    policy, learner = _policy(robot)
    site = blocking_site(tmp_path / "site", NOT_ON_A_ROBOT_COMPUTER)
    report = tmp_path / "imported.json"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
        "FEDRL_IMPORT_REPORT": str(report),
    }
    # Execute: fedclient drive in a process where importing torch fails
    done = subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "drive", "--config", str(robot),
         "--policy", str(policy), "--episodes", "4"],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    # Assert: it drove 4 episodes, imported nothing of torch or of the learners
    assert done.returncode == 0, done.stderr[-3000:]
    imported = json.loads(report.read_text())
    assert "fedclient.onnx_policy" in imported and "onnxruntime" in imported
    assert [m for m in imported if m.split(".")[0] in NOT_ON_A_ROBOT_COMPUTER] == []
    assert [
        m for m in imported if m.startswith(("fedclient.learner.ddqn", "fedclient.learner.ppo"))
    ] == []
    rows = [
        json.loads(line) for line in (tmp_path / "out" / "drive.jsonl").read_text().splitlines()
    ]
    assert len(rows) == 4
    # ...and it behaved as the torch policy does on the same episodes
    cfg = load_robot_config(robot)
    env_ = make_env(cfg)
    try:
        expected = learner.evaluate(env_, 4, seed=cfg.robot.seed + DRIVE_SEED_OFFSET)
    finally:
        env_.close()
    assert [r["steps"] for r in rows] == [r.steps for r in expected]
    assert [r["reward"] for r in rows] == pytest.approx([r.total_return for r in expected])
    summary = json.loads((tmp_path / "out" / "drive_summary.json").read_text())
    assert summary["episodes"] == 4 and summary["policy"] == str(policy)


def test_a_policy_for_another_task_is_refused(tmp_path: Path) -> None:
    policy, _ = _policy(_robot(tmp_path / "a", actions="continuous"))
    other = _robot(tmp_path / "b")  # discrete actions
    command = [sys.executable, "-m", "fedclient.cli", "drive", "--config", str(other),
               "--policy", str(policy)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "not trained for this robot's [task] (actions continuous -> discrete" in done.stderr
    # --allow-task-change accepts other speeds, never spaces the graph cannot take
    done = subprocess.run([*command, "--allow-task-change"], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 2
    assert "trained for the action space Box" in done.stderr and "Discrete(3)" in done.stderr
