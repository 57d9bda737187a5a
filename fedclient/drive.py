"""``fedclient drive``: a robot runs an exported ONNX policy, without torch.

    fedclient drive --config ROBOT.toml --policy policy.onnx [--episodes N] [--out DIR]

The robot file's bridge and task are built exactly as for training (``fedclient.envs``), so
every episode goes through the same safety layer: the bridge owns the command stream and its
limits, the task halts the base at every episode end and, on a base that cannot teleport, has
the bridge recover before the next one; SIGTERM and Ctrl-C stop the base (``run_command``).

Before any bridge is built, the file's graph is checked and run on probe observations
(:class:`~fedclient.onnx_policy.OnnxPolicy`), and the task it was trained on (its
``fedrl.task``) is compared with the robot's ``[task]`` on the fields that decide what the
policy sees and what its actions do (:data:`DYNAMICS`): a discrete policy has the same
``Discrete(3)`` at any speed or control period, so only this tells a policy trained at
0.2 m/s from one trained at 0.5 m/s. A difference, or a file that records no task (a
Gymnasium environment's policy, or a file from another tool), is refused unless
``--allow-task-change`` is given; then each difference is logged as a warning and listed in
``drive_summary.json`` (``task_changed``). Once the bridge is up, the policy's spaces (from
the file) must be the task's. ``drive.jsonl`` (one line per episode, as ``eval.jsonl``) and
``drive_summary.json`` go to ``--out`` (default: ``[robot] out``).

Nothing here imports torch or a learner implementation: ``pip install 'fedrl[drive]'`` and
the robot's bridge extra are all a robot computer needs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fedclient.config import RobotConfig
from fedclient.envs import make_env
from fedclient.evaluation import summarize
from fedclient.learner.episodes import play
from fedclient.logs import append_jsonl, eval_rows
from fedclient.onnx_policy import OnnxPolicy
from fedclient.progress import Progress
from fedclient.task import NavigationConfig

logger = logging.getLogger(__name__)

DRIVE_SEED_OFFSET = 2_000_003
"""Driving episodes are seeded away from training and evaluation."""


DYNAMICS = (
    "control_period",
    "forward_speed",
    "turn_speed",
    "actions",
    "observe_velocity",
    "normalize_observations",
    "arena_size",
    "range_rays",
)
"""``[task]`` fields a policy must be driven with as trained: what its actions do (speeds, the
period each is held), what it observes and how it is scaled; ``reverse_speed`` too with
continuous actions, ``range_max`` too with range rays."""


def task_changes(trained: Mapping[str, Any], task: NavigationConfig) -> list[str]:
    """Each :data:`DYNAMICS` field where ``trained`` (a policy file's ``fedrl.task``) and the
    robot's ``task`` differ, as ``"field trained -> robot"``. A field the file lacks counts as
    its default (the file predates it, so its policy was trained with the default)."""
    robot = dataclasses.asdict(task)
    trained = {**dataclasses.asdict(NavigationConfig()), **trained}
    fields = list(DYNAMICS)
    if "continuous" in (trained["actions"], robot["actions"]):
        fields.append("reverse_speed")
    if trained["range_rays"] or robot["range_rays"]:
        fields.append("range_max")
    return [f"{k} {trained[k]} -> {robot[k]}" for k in fields if not _same(trained[k], robot[k])]


def _same(a: object, b: object) -> bool:
    """Equal values; numbers within float rounding (a JSON round trip, ``4`` for ``4.0``)."""
    if isinstance(a, int | float) and isinstance(b, int | float) and float in (type(a), type(b)):
        return math.isclose(a, b, rel_tol=1e-9)
    return a == b


def _check_task(policy: OnnxPolicy, task: NavigationConfig, allow_change: bool) -> list[str]:
    """The task differences ``--allow-task-change`` accepted (logged); ``ValueError`` for any
    without it."""
    trained = policy.metadata.get("task")
    if trained is not None and not isinstance(trained, dict):
        raise ValueError(f"{policy.path}: its fedrl.task metadata is not a task: {trained!r}")
    changes = ["the file records no task"] if trained is None else task_changes(trained, task)
    if trained is None and not allow_change:
        raise ValueError(
            f"{policy.path} records no task (fedrl.task), so its speeds and control period "
            "cannot be checked against this robot's [task]; --allow-task-change drives it "
            "anyway"
        )
    if changes and not allow_change:
        raise ValueError(
            f"{policy.path} was not trained for this robot's [task] ({'; '.join(changes)}): "
            "its actions would make other motions than the ones it learnt. Give the robot "
            "the [task] it was trained with (the file's fedrl.task), or retrain; "
            "--allow-task-change drives it anyway"
        )
    for change in changes:
        logger.warning("--allow-task-change: driving %s on another task: %s", policy.path, change)
    return changes


def drive(
    cfg: RobotConfig,
    policy_path: Path,
    episodes: int,
    out: Path,
    *,
    allow_task_change: bool = False,
) -> dict[str, float]:
    """Run ``episodes`` episodes of the policy at ``policy_path`` on robot ``cfg``; returns the
    summary (as an evaluation's) and writes ``drive.jsonl`` and ``drive_summary.json``. The
    policy and its task are checked before the bridge is built (``ValueError``);
    ``allow_task_change`` accepts a task that differs from the trained one."""
    policy = OnnxPolicy(policy_path)
    changed = _check_task(policy, cfg.task, allow_task_change)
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
    record: dict[str, Any] = {"agent": cfg.robot.id, "policy": str(policy_path), **summary}
    if changed:
        record["task_changed"] = changed
    text = json.dumps(record, indent=2)
    (out / "drive_summary.json").write_text(text)
    return summary
