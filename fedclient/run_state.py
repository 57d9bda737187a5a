"""The federated loop's checkpoint: its place in the federation and its learner's state.

A checkpoint directory::

    run.json            the commit point: format, the RunState, and the name of ...
    learner-<token>/    ... the directory the learner saved into (a fresh one every time)

A save lets the learner write a new directory, then replaces ``run.json`` atomically (fsync,
rename, fsync of the directory); older learner directories are removed after that. A crash at
any moment leaves the previous checkpoint or the new one, never a mix. The learner knows
nothing of this layout: it is only given a directory.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fedclient.learner.base import Learner
from fedrl.files import write_atomic

RUN_STATE = "run.json"
RUN_STATE_FORMAT = 1


@dataclass(frozen=True, kw_only=True)
class PendingUpdate:
    """An update trained and saved (``pending_update.npz``) but not yet acknowledged."""

    id: str
    """The update's id: a re-send after a restart carries the same one (counted once)."""
    base: int
    """The global version it was trained from."""
    samples: int
    """Environment steps behind it."""
    metrics: dict[str, float]
    """Figures sent with it (mean return, success rate, the learner's metrics)."""


@dataclass(frozen=True, kw_only=True)
class RunState:
    """The robot's place in the federation: what the checkpoint keeps besides the learner."""

    held_version: int = -1
    """The global version the robot last trained from or adopted (-1: none yet)."""
    round: int = 0
    """Rounds this robot has trained (1-based once training started)."""
    trained_on: int | None = None
    """The version its last finished round trained from (async: never twice on one version)."""
    pending: PendingUpdate | None = None
    """The update to push before anything else."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunState:
        pending = data.get("pending")
        return cls(
            held_version=int(data["held_version"]),
            round=int(data["round"]),
            trained_on=data.get("trained_on"),
            pending=PendingUpdate(**pending) if pending is not None else None,
        )


def has_checkpoint(directory: Path) -> bool:
    """Whether ``directory`` holds a committed checkpoint of the federated loop."""
    return (directory / RUN_STATE).is_file()


def save_run(directory: Path, learner: Learner, state: RunState) -> None:
    """Checkpoint ``learner`` and ``state``: the learner saves into a new directory, then
    ``run.json`` naming it replaces the old one atomically (the commit point)."""
    name = f"learner-{secrets.token_hex(8)}"
    (directory / name).mkdir(parents=True)
    learner.save(directory / name)
    manifest = {"format": RUN_STATE_FORMAT, "learner": name, "state": state.to_json()}
    write_atomic(directory / RUN_STATE, lambda f: f.write(json.dumps(manifest, indent=2).encode()))
    for old in directory.glob("learner-*"):
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)


def restore_run(directory: Path, learner: Learner) -> RunState:
    """Restore ``learner`` from the checkpoint in ``directory`` and return the run's state."""
    manifest = json.loads((directory / RUN_STATE).read_text())
    if manifest.get("format") != RUN_STATE_FORMAT:
        raise ValueError(f"{directory}: unknown checkpoint format {manifest.get('format')!r}")
    learner.restore(directory / manifest["learner"])
    return RunState.from_json(manifest["state"])
