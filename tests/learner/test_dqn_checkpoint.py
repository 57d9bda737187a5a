"""Checkpoints resume bit-identically, commit atomically and clean up after themselves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fedclient.learner.ddqn import (
    CheckpointError,
    DQNAgent,
    DQNConfig,
    checkpoint_exists,
    load_checkpoint,
    save_checkpoint,
)

CONFIG = DQNConfig(
    hidden_sizes=(16, 16),
    batch_size=8,
    burn_in=16,
    buffer_size=64,  # small enough to have wrapped around by the time we save
    learn_every=1,
    target_sync_every=10,
    epsilon_decay=0.9,
    seed=3,
)


def _drive(agent: DQNAgent, steps: int, seed: int) -> list[int]:
    """Feed the agent a fixed pseudo-random stream of transitions; return its actions."""
    stream = np.random.default_rng(seed)
    actions = []
    obs = stream.normal(size=4).astype(np.float32)
    for t in range(steps):
        action = agent.act(obs)
        actions.append(action)
        next_obs = stream.normal(size=4).astype(np.float32)
        done = t % 7 == 6
        agent.observe(obs, action, float(stream.normal()), next_obs, terminated=done)
        if done:
            agent.end_episode()
        obs = next_obs
    return actions


def _same_parameters(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(
        torch.equal(x, y)
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def test_resumed_agent_continues_bit_identically(tmp_path: Path) -> None:
    agent = DQNAgent((4,), 3, CONFIG)
    _drive(agent, 100, seed=0)
    agent.set_proximal_anchor(agent.get_weights(), mu=0.1)
    _drive(agent, 5, seed=1)
    save_checkpoint(agent, tmp_path, metadata={"global_version": 7})

    resumed, metadata = load_checkpoint(tmp_path)
    assert metadata == {"global_version": 7}
    assert (resumed.steps, resumed.episodes, resumed.updates) == (
        agent.steps,
        agent.episodes,
        agent.updates,
    )
    assert resumed.epsilon == agent.epsilon
    assert resumed.config == agent.config

    assert _drive(resumed, 60, seed=2) == _drive(agent, 60, seed=2)
    assert _same_parameters(resumed.online, agent.online)
    assert _same_parameters(resumed.target, agent.target)
    assert resumed.last_loss == agent.last_loss


def test_a_fresh_agent_with_the_same_seed_would_not_match(tmp_path: Path) -> None:
    """Guards the test above: without restoring, the continuation differs."""
    agent = DQNAgent((4,), 3, CONFIG)
    _drive(agent, 105, seed=0)
    fresh = DQNAgent((4,), 3, CONFIG)
    fresh.steps, fresh.episodes = agent.steps, agent.episodes
    _drive(fresh, 60, seed=2)
    _drive(agent, 60, seed=2)
    assert not _same_parameters(fresh.online, agent.online)


def test_saving_again_replaces_the_data_files(tmp_path: Path) -> None:
    agent = DQNAgent((4,), 3, CONFIG)
    save_checkpoint(agent, tmp_path)
    _drive(agent, 20, seed=0)
    save_checkpoint(agent, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 3, names
    assert names[0] == "checkpoint.json"
    assert load_checkpoint(tmp_path).agent.steps == 20


def test_a_crash_while_saving_leaves_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    agent = DQNAgent((4,), 3, CONFIG)
    _drive(agent, 30, seed=0)
    save_checkpoint(agent, tmp_path)
    _drive(agent, 30, seed=1)

    def crash(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", crash)  # networks written, replay fails, manifest not
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(agent, tmp_path)
    monkeypatch.undo()
    assert load_checkpoint(tmp_path).agent.steps == 30
    assert not list(tmp_path.glob(".*.tmp"))
    save_checkpoint(agent, tmp_path)  # the next save also removes the orphaned networks file
    assert len(list(tmp_path.iterdir())) == 3


def test_missing_checkpoint_is_reported(tmp_path: Path) -> None:
    assert not checkpoint_exists(tmp_path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path)
    save_checkpoint(DQNAgent((4,), 3, CONFIG), tmp_path / "robot1")
    assert checkpoint_exists(tmp_path / "robot1")


def test_unknown_format_is_rejected(tmp_path: Path) -> None:
    save_checkpoint(DQNAgent((4,), 3, CONFIG), tmp_path)
    manifest = tmp_path / "checkpoint.json"
    manifest.write_text(manifest.read_text().replace('"format": 1', '"format": 99'))
    with pytest.raises(CheckpointError, match="format 99"):
        load_checkpoint(tmp_path)


def test_a_missing_data_file_is_reported(tmp_path: Path) -> None:
    save_checkpoint(DQNAgent((4,), 3, CONFIG), tmp_path)
    next(tmp_path.glob("replay-*.npz")).unlink()
    with pytest.raises(CheckpointError, match="incomplete checkpoint"):
        load_checkpoint(tmp_path)
