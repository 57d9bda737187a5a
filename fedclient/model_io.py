"""Models on disk: named float32 arrays in an ``.npz`` (read with ``allow_pickle=False``), and
the model card beside it (``model.json``: what learner made it, for which spaces and task), which
``fedclient export`` reads to rebuild the policy."""

from __future__ import annotations

import dataclasses
import json
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from fedclient.learner.base import Env, Weights
from fedclient.spaces import describe_space
from fedrl.files import write_atomic

if TYPE_CHECKING:
    from fedclient.config import RobotConfig

CARD_FORMAT = 1


def save_model(path: Path, weights: Mapping[str, npt.NDArray[Any]]) -> None:
    """Write named arrays as ``.npz`` atomically and durably (temp file, fsync, rename): a
    checkpoint may name the file, so it must never be older than the checkpoint."""
    write_atomic(path, lambda f: np.savez(f, **weights))  # type: ignore[arg-type]


def load_model(path: Path) -> Weights:
    """The named float32 arrays of a ``.npz``; ``ValueError`` naming the file if it is missing,
    cut short, damaged or not an ``.npz`` of arrays."""
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # (a lone .npy array)
            raise ValueError("a single array, not an .npz of named arrays")
        with loaded as data:
            return {name: np.asarray(data[name], dtype=np.float32) for name in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(
            f"{path}: cannot read model ({reason}): the file is missing, cut short or not a "
            "model .npz; write it again, or give another"
        ) from exc


def as_weights(arrays: Mapping[str, npt.NDArray[Any]]) -> Weights:
    """Named float32 arrays (what learners take) from any received mapping."""
    return {name: np.asarray(a, dtype=np.float32) for name, a in arrays.items()}


def model_card(cfg: RobotConfig, env: Env) -> dict[str, Any]:
    """What a model trained by robot ``cfg`` on ``env`` is: its learner (type and options),
    the observation and action spaces, and the environment (a Gymnasium id, or the navigation
    task's configuration)."""
    spec = getattr(env, "spec", None)
    return {
        "format": CARD_FORMAT,
        "learner": {"type": cfg.learner_type, **_plain(dataclasses.asdict(cfg.learner))},
        "observation_space": describe_space(env.observation_space),
        "action_space": describe_space(env.action_space),
        "env": spec.id if spec is not None else "fedrl/Navigation-v0",
        "task": None if spec is not None else dataclasses.asdict(cfg.task),
        "bridge": None if spec is not None else cfg.bridge_type,
    }


def save_model_card(path: Path, cfg: RobotConfig, env: Env) -> None:
    """Write :func:`model_card` as JSON (atomically, durably) to ``path``."""
    text = json.dumps(model_card(cfg, env), indent=2)
    write_atomic(path, lambda f: f.write(text.encode()))


def load_model_card(path: Path) -> dict[str, Any]:
    """The model card at ``path``; ``ValueError`` naming the file if missing or unreadable."""
    try:
        card = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the model card: {exc}") from exc
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise ValueError(f"{path}: not a model card of format {CARD_FORMAT}")
    return card


def _plain(value: Any) -> Any:
    """Tuples as lists (JSON)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
