"""The federated loop's checkpoint: its place in the federation and its learner's state.

A checkpoint directory::

    run.json            the commit point: format, the RunState, and the name of ...
    learner-<token>/    ... the directory the learner saved into (a fresh one every time)

A save lets the learner write a new directory, then replaces ``run.json`` atomically (fsync,
rename, fsync of the directory); older learner directories are removed after that. A crash at
any moment leaves the previous checkpoint or the new one, never a mix. The learner knows
nothing of this layout: it is only given a directory. :func:`save_state` commits a new run
state with the learner directory already committed (nothing of the learner is written again).

A checkpoint that cannot be read (a damaged ``run.json``, a learner file cut short by a disk
fault) is a :class:`DamagedCheckpoint` naming the file and what to do, never a raw traceback.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fedclient.learner.base import ConfigChanged, Learner
from fedrl.files import write_atomic

RUN_STATE = "run.json"
RUN_STATE_FORMAT = 1
LEGACY_UPDATE_FILE = "pending_update.npz"
"""The one file name of every pending update in checkpoints that name none (fedrl before
per-update files); such a checkpoint still resumes."""


class DamagedCheckpoint(ValueError):
    """The checkpoint cannot be read; the message names the file and what to do."""


def _damaged(path: Path, directory: Path, exc: BaseException) -> DamagedCheckpoint:
    return DamagedCheckpoint(
        f"{path}: the robot's checkpoint is damaged ({type(exc).__name__}: {exc}); move "
        f"{directory} away to start this robot afresh (it then trains from the server's "
        "current model)"
    )


def update_file(update_id: str) -> str:
    """The name, in the robot's output directory, of the file holding update ``update_id``."""
    return f"pending_update-{update_id}.npz"


@dataclass(frozen=True, kw_only=True)
class PendingUpdate:
    """An update trained and saved (its ``file``) but not yet known to need no more sending."""

    id: str
    """The update's id: a re-send after a restart carries the same one (counted once)."""
    base: int
    """The global version it was trained from."""
    samples: int
    """Environment steps behind it."""
    metrics: dict[str, float]
    """Figures sent with it (mean return, success rate, the learner's metrics)."""
    file: str = LEGACY_UPDATE_FILE
    """Its weights' file in the robot's output directory (:func:`update_file`): one per
    update, so a crash between writing a new one and committing the checkpoint that names it
    leaves the old update whole under the old id."""

    def __post_init__(self) -> None:
        if Path(self.file).name != self.file or not self.file.endswith(".npz"):
            raise ValueError(f"a pending update's file must be a plain .npz name: {self.file!r}")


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
    """The update to push before anything else (on disk: until it needs no more sending)."""
    final_version: int | None = None
    """The run's final global version once the run is complete and its final model saved
    (``model.npz``); None while the run goes on."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunState:
        pending = data.get("pending")
        final = data.get("final_version")
        return cls(
            held_version=int(data["held_version"]),
            round=int(data["round"]),
            trained_on=data.get("trained_on"),
            pending=PendingUpdate(**pending) if pending is not None else None,
            final_version=int(final) if final is not None else None,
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
    _commit(directory, name, state)
    for old in directory.glob("learner-*"):
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)


def save_state(directory: Path, state: RunState) -> None:
    """Commit ``state`` with the learner state the checkpoint in ``directory`` holds (for a
    change of the run's place only, such as an update that needs no more sending)."""
    _commit(directory, _learner_name(directory, _read_manifest(directory)), state)


def restore_run(directory: Path, learner: Learner) -> RunState:
    """Restore ``learner`` from the checkpoint in ``directory`` and return the run's state;
    :class:`DamagedCheckpoint` if any of it cannot be read."""
    manifest = _read_manifest(directory)
    try:
        state = RunState.from_json(manifest["state"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _damaged(directory / RUN_STATE, directory, exc) from exc
    saved = directory / _learner_name(directory, manifest)
    try:
        learner.restore(saved)
    except ConfigChanged:  # (the robot file's fault, not the checkpoint's)
        raise
    except Exception as exc:  # (a learner is a plugin: whatever its reader raises on bad bytes)
        raise _damaged(saved, directory, exc) from exc
    return state


def _commit(directory: Path, learner_name: str, state: RunState) -> None:
    manifest = {"format": RUN_STATE_FORMAT, "learner": learner_name, "state": state.to_json()}
    write_atomic(directory / RUN_STATE, lambda f: f.write(json.dumps(manifest, indent=2).encode()))


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / RUN_STATE
    try:
        manifest = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:  # (bad JSON and bad UTF-8 are ValueErrors)
        raise _damaged(path, directory, exc) from exc
    if not isinstance(manifest, dict):
        raise _damaged(path, directory, ValueError("not a JSON object"))
    if manifest.get("format") != RUN_STATE_FORMAT:
        raise ValueError(f"{directory}: unknown checkpoint format {manifest.get('format')!r}")
    return manifest


def _learner_name(directory: Path, manifest: dict[str, Any]) -> str:
    name = manifest.get("learner")
    if not isinstance(name, str) or Path(name).name != name or not name.startswith("learner-"):
        raise _damaged(directory / RUN_STATE, directory, ValueError(f"bad learner {name!r}"))
    return name
