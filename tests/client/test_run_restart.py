"""A robot restarted from its checkpoint: it sees the episodes it saw before (spawns and
targets), and it says which edited [learner] settings it cannot take, refusing the ones that
would change its network."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fedclient.config import RobotConfig, parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun, run_federated
from fedclient.learner.base import ConfigChanged, Env
from fedclient.learner.ddqn import DQNLearner
from fedclient.model_io import save_model
from fedclient.run_state import DamagedCheckpoint
from fedclient.task import NavigationEnv

Reset = tuple[int | None, tuple[float, ...]]


def _robot(out: Path, **learner: Any) -> RobotConfig:
    return parse_robot_config(
        {
            "robot": {"id": "a", "seed": 1, "out": str(out)},
            "train": {"episodes_per_round": 2, "max_episode_steps": 20},
            "learner": {"burn_in": 32, **learner},
        }
    )


@pytest.fixture
def env() -> Iterator[Env]:
    e = make_env(_robot(Path("unused")))
    yield e
    e.close()


def _round_resets(cfg: RobotConfig, out: Path, env: Env) -> list[Reset]:
    """Start (or resume) the robot in ``out`` and train one round from its own weights;
    the seed and target of every reset of that round."""
    run = FederatedRun(cfg, out, env)
    task, seen = env.unwrapped, []
    assert isinstance(task, NavigationEnv)
    reset = task.reset

    def recording(*, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        result = reset(seed=seed, options=options)
        seen.append((seed, tuple(round(v, 6) for v in task.target)))
        return result

    task.reset = recording  # type: ignore[method-assign]
    try:
        run._train_round(0, run.learner.get_weights(), 0.0)
    finally:
        del task.reset  # (the instance attribute: the method again)
    return seen


def test_restarts_from_one_checkpoint_see_the_same_spawns_and_targets(
    tmp_path: Path, env: Env
) -> None:
    # Prepare: a robot that trained and checkpointed round 1, copied twice
    _round_resets(_robot(tmp_path / "a"), tmp_path / "a", env)
    for copy in ("b", "c"):
        shutil.copytree(tmp_path / "a", tmp_path / copy)
    # Execute: round 2 in the robot that never stopped, and in two restarts of its copies
    # (each a new FederatedRun from the checkpoint, as after a reboot)
    went_on = _round_resets(_robot(tmp_path / "a"), tmp_path / "a", env)
    restarts = [_round_resets(_robot(tmp_path / c), tmp_path / c, env) for c in ("b", "c")]
    # Assert: the first reset of round 2 is seeded from (robot seed, round), every time
    assert restarts[0] == restarts[1] == went_on
    assert went_on[0][0] == _robot(tmp_path).robot.round_seed(2) != 1
    assert [seed for seed, _ in went_on[1:]] == [None]  # later resets go on from that seed


def test_round_seeds_depend_on_the_robot_seed_and_the_round() -> None:
    section = _robot(Path("o")).robot
    assert section.round_seed(1) == 1  # round 1 keeps the robot's seed, as `fedclient train`
    seeds = {section.round_seed(r) for r in range(1, 50)}
    assert len(seeds) == 49
    other = parse_robot_config({"robot": {"seed": 2}}).robot
    assert other.round_seed(5) != section.round_seed(5)
    assert section.round_seed(5) == _robot(Path("p")).robot.round_seed(5)


def _completed_run(out: Path, env: Env) -> None:
    """A robot in ``out`` whose run completed after one round (what ``fedclient run`` then
    evaluates again without the server)."""
    run = FederatedRun(_robot(out), out, env)
    run._train_round(0, run.learner.get_weights(), 0.0)
    run.final_version = 1
    save_model(out / "model.npz", run.learner.get_weights())
    run.record_completion()
    run.log.close()


def test_a_restart_names_the_edited_learner_options_it_does_not_use(
    tmp_path: Path, env: Env, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a completed run, its robot file then edited (learning rate, exploration floor)
    out = tmp_path / "a"
    _completed_run(out, env)
    edited = _robot(out, learning_rate=1e-4, epsilon_end=0.2)
    # Execute: `fedclient run` again
    with caplog.at_level("WARNING", logger="fedclient.learner.base"):
        run_federated(edited, out, 1)
    # Assert: the warning names exactly the two edits and their saved values, and
    # run_config.json records what the learner uses (the checkpoint's), not the file's
    warnings = [r.getMessage() for r in caplog.records if "not used" in r.getMessage()]
    assert len(warnings) == 1
    assert "learning_rate = 0.0001 (saved: 0.001)" in warnings[0]
    assert "epsilon_end = 0.2 (saved: 0.05)" in warnings[0]
    assert warnings[0].count(" = ") == 2
    recorded = json.loads((out / "run_config.json").read_text())["learner"]
    assert (recorded["learning_rate"], recorded["epsilon_end"]) == (1e-3, 0.05)
    assert recorded["type"] == "ddqn"


def test_a_restart_with_the_same_options_says_nothing(
    tmp_path: Path, env: Env, caplog: pytest.LogCaptureFixture
) -> None:
    _completed_run(tmp_path / "a", env)
    with caplog.at_level("WARNING", logger="fedclient.learner.base"):
        FederatedRun(_robot(tmp_path / "a"), tmp_path / "a", env).log.close()
    assert not caplog.records


def test_a_restart_that_would_change_the_network_is_refused(tmp_path: Path, env: Env) -> None:
    # Prepare: a completed run and its run_config.json
    out = tmp_path / "a"
    _completed_run(out, env)
    run_federated(_robot(out), out, 1)
    before = (out / "run_config.json").read_text()
    # Execute / Assert: other hidden layers are refused, as the file's fault, not damage
    with pytest.raises(ConfigChanged, match=r"hidden_sizes cannot change when a run resumes") as e:
        run_federated(_robot(out, hidden_sizes=[32, 32]), out, 1)
    assert not isinstance(e.value, DamagedCheckpoint)
    assert "hidden_sizes = (32, 32) (saved: (128, 128, 64, 64, 32, 32))" in str(e.value)
    assert (out / "run_config.json").read_text() == before
    # the checkpoint is untouched: the original file still resumes it
    again = FederatedRun(_robot(out), out, env)
    again.log.close()
    learner = again.learner
    assert isinstance(learner, DQNLearner) and learner.config.hidden_sizes[0] == 128
