"""Save and resume a learner: networks, optimiser, counters, RNG, FedProx anchor, replay buffer.

A checkpoint is a directory holding three files::

    checkpoint.json          the manifest: config, counters, RNG state, user metadata, and
                             the names of the two data files below
    networks-<token>.pt      torch.save of tensors only (online, target, Adam, anchor);
                             loaded with weights_only=True
    replay-<token>.npz       the replay buffer (numpy, loaded with allow_pickle=False)

Each save writes fresh data files under a new token, each through a temp file, fsync and
``os.replace``, and only then replaces the manifest the same way. The manifest is the commit
point: a crash at any moment leaves either the old checkpoint or the new one, never a mix.
Data files no manifest refers to are deleted after the commit.

Epsilon is not state of its own (it is a function of the counters); the manifest records it for
people reading the file. The last loss is not saved.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
import torch

from fedclient.learner.ddqn.agent import DQNAgent
from fedclient.learner.ddqn.config import DQNConfig
from fedrl.files import write_atomic

FORMAT_VERSION = 1
MANIFEST = "checkpoint.json"


class Checkpoint(NamedTuple):
    """A resumed agent and the metadata that was saved with it."""

    agent: DQNAgent
    metadata: dict[str, Any]


class CheckpointError(ValueError):
    """A checkpoint directory is missing, incomplete or of an unknown format."""


def checkpoint_exists(directory: str | os.PathLike[str]) -> bool:
    """True if ``directory`` holds a committed checkpoint."""
    return (Path(directory) / MANIFEST).is_file()


def save_checkpoint(
    agent: DQNAgent,
    directory: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write ``agent`` (and JSON-serialisable ``metadata``) to ``directory`` atomically."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(8)
    networks, replay = f"networks-{token}.pt", f"replay-{token}.npz"
    anchor, mu = agent.proximal_anchor
    tensors = {
        "online": agent.online.state_dict(),
        "target": agent.target.state_dict(),
        "optimizer": agent.optimizer.state_dict(),
        "anchor": {} if anchor is None else {k: torch.from_numpy(v) for k, v in anchor.items()},
    }
    manifest = {
        "format": FORMAT_VERSION,
        "networks": networks,
        "replay": replay,
        "obs_shape": list(agent.obs_shape),
        "n_actions": agent.n_actions,
        "config": agent.config.to_dict(),
        "steps": agent.steps,
        "episodes": agent.episodes,
        "updates": agent.updates,
        "epsilon": agent.epsilon,
        "rng": agent.rng.bit_generator.state,
        "proximal_mu": mu if anchor is not None else None,
        "metadata": dict(metadata or {}),
    }
    manifest_text = json.dumps(manifest, indent=2)  # fail before writing anything
    write_atomic(root / networks, lambda f: torch.save(tensors, f))
    write_atomic(
        root / replay, lambda f: np.savez(f, **cast(dict[str, Any], agent.replay.state_dict()))
    )
    write_atomic(root / MANIFEST, lambda f: f.write(manifest_text.encode()))
    _remove_stale(root, keep={networks, replay})


def load_checkpoint(directory: str | os.PathLike[str]) -> Checkpoint:
    """Rebuild the agent saved in ``directory``, exactly as it was (same config as saved).

    Raises ``CheckpointError`` if the directory holds no checkpoint or an incomplete one.
    """
    root = Path(directory)
    try:
        manifest = json.loads((root / MANIFEST).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint in {root} ({MANIFEST} not found)") from None
    if manifest.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"unknown checkpoint format {manifest.get('format')!r} in {root}")
    try:
        return _restore(root, manifest)
    except (FileNotFoundError, KeyError) as exc:
        raise CheckpointError(f"incomplete checkpoint in {root}: {exc!r}") from exc


def _restore(root: Path, manifest: dict[str, Any]) -> Checkpoint:
    config = DQNConfig.from_mapping(manifest["config"])
    agent = DQNAgent(tuple(manifest["obs_shape"]), manifest["n_actions"], config)
    tensors = torch.load(root / manifest["networks"], weights_only=True)
    agent.online.load_state_dict(tensors["online"])
    agent.target.load_state_dict(tensors["target"])
    agent.optimizer.load_state_dict(tensors["optimizer"])
    if tensors["anchor"]:
        weights = {k: v.numpy() for k, v in tensors["anchor"].items()}
        agent.set_proximal_anchor(weights, manifest["proximal_mu"])
    with np.load(root / manifest["replay"], allow_pickle=False) as replay:
        agent.replay.load_state_dict({name: replay[name] for name in replay.files})
    agent.rng.bit_generator.state = manifest["rng"]
    agent.steps = manifest["steps"]
    agent.episodes = manifest["episodes"]
    agent.updates = manifest["updates"]
    return Checkpoint(agent=agent, metadata=manifest["metadata"])


def _remove_stale(root: Path, *, keep: set[str]) -> None:
    for pattern in ("networks-*.pt", "replay-*.npz"):
        for path in root.glob(pattern):
            if path.name not in keep:
                path.unlink(missing_ok=True)
