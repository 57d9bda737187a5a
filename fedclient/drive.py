"""``fedclient drive``: a robot runs an exported ONNX policy, without torch.

    fedclient drive --config ROBOT.toml --policy policy.onnx [--episodes N] [--out DIR]

The robot file's bridge and task are built exactly as for training (``fedclient.envs``), so
every episode goes through the same safety layer: the bridge owns the command stream and its
limits, the task halts the base at every episode end and, on a base that cannot teleport, has
the bridge recover before the next one; SIGTERM and Ctrl-C stop the base (``run_command``).
The policy's spaces (from the file) must be the task's. ``drive.jsonl`` (one line per episode,
as ``eval.jsonl``) and ``drive_summary.json`` go to ``--out`` (default: ``[robot] out``).

Nothing here imports torch or a learner implementation: ``pip install 'fedrl[drive]'`` and
the robot's bridge extra are all a robot computer needs.
"""

from __future__ import annotations

import json
from pathlib import Path

from fedclient.config import RobotConfig
from fedclient.envs import make_env
from fedclient.evaluation import summarize
from fedclient.learner.episodes import play
from fedclient.logs import append_jsonl, eval_rows
from fedclient.onnx_policy import OnnxPolicy
from fedclient.progress import Progress

DRIVE_SEED_OFFSET = 2_000_003
"""Driving episodes are seeded away from training and evaluation."""


def drive(cfg: RobotConfig, policy_path: Path, episodes: int, out: Path) -> dict[str, float]:
    """Run ``episodes`` episodes of the policy at ``policy_path`` on robot ``cfg``; returns the
    summary (as an evaluation's) and writes ``drive.jsonl`` and ``drive_summary.json``."""
    policy = OnnxPolicy(policy_path)
    progress = Progress(cfg.robot.id, episodes, phase="drive", every=cfg.train.progress_every)
    try:
        env = make_env(cfg)
        try:
            policy.check(env)
            records = play(
                env,
                policy,
                episodes=episodes,
                seed=cfg.robot.seed + DRIVE_SEED_OFFSET,
                on_episode=progress.on_episode,
            )
        finally:  # (the robot first: nothing that fails after may leave it driving)
            env.close()
    finally:
        progress.close()
    out.mkdir(parents=True, exist_ok=True)
    (out / "drive.jsonl").unlink(missing_ok=True)
    append_jsonl(out / "drive.jsonl", eval_rows(cfg.robot.id, records))
    summary = summarize(records)
    text = json.dumps({"agent": cfg.robot.id, "policy": str(policy_path), **summary}, indent=2)
    (out / "drive_summary.json").write_text(text)
    return summary
