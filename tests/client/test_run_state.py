"""The federated loop's checkpoint: run.json commits the run state and the learner's directory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from fedclient.learner.ddqn import DQNConfig, DQNLearner
from fedclient.run_state import PendingUpdate, RunState, has_checkpoint, restore_run, save_run

SPACES = (spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32), spaces.Discrete(2))
CONFIG = DQNConfig(hidden_sizes=(8,), batch_size=4, burn_in=4, buffer_size=16)


def _learner(seed: int) -> DQNLearner:
    return DQNLearner(*SPACES, DQNConfig(**{**CONFIG.to_dict(), "seed": seed}))


def test_state_and_learner_come_back_as_saved(tmp_path: Path) -> None:
    state = RunState(
        held_version=3,
        round=4,
        trained_on=3,
        pending=PendingUpdate(id="u4", base=3, samples=120, metrics={"mean_return": 0.5}),
    )
    saved = _learner(1)
    assert not has_checkpoint(tmp_path)
    save_run(tmp_path, saved, state)
    other = _learner(2)  # a different initialisation, replaced by what was saved
    assert restore_run(tmp_path, other) == state
    for name, array in saved.get_weights().items():
        np.testing.assert_array_equal(other.get_weights()[name], array)
    assert json.loads((tmp_path / "run.json").read_text())["state"]["pending"]["id"] == "u4"


def test_a_crash_while_saving_keeps_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a committed checkpoint, then a save whose learner fails halfway
    learner = _learner(1)
    save_run(tmp_path, learner, RunState(round=1))
    before = learner.get_weights()
    learner.set_weights({k: v + 1.0 for k, v in before.items()})

    def crash(directory: Path) -> None:
        (directory / "half-written").write_bytes(b"...")
        raise OSError("disk full")

    monkeypatch.setattr(learner, "save", crash)
    # Execute
    with pytest.raises(OSError, match="disk full"):
        save_run(tmp_path, learner, RunState(round=2))
    monkeypatch.undo()
    # Assert: the previous state and weights are what a restart finds
    fresh = _learner(3)
    assert restore_run(tmp_path, fresh).round == 1
    for name, array in before.items():
        np.testing.assert_array_equal(fresh.get_weights()[name], array)
    # the next save commits and removes every other learner directory, the orphan included
    save_run(tmp_path, learner, RunState(round=2))
    assert len(list(tmp_path.glob("learner-*"))) == 1


def test_an_unknown_format_is_refused(tmp_path: Path) -> None:
    save_run(tmp_path, _learner(1), RunState())
    manifest = json.loads((tmp_path / "run.json").read_text())
    (tmp_path / "run.json").write_text(json.dumps({**manifest, "format": 99}))
    with pytest.raises(ValueError, match="unknown checkpoint format 99"):
        restore_run(tmp_path, _learner(1))
