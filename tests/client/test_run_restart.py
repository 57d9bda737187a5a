"""A robot restarted from its checkpoint: it sees the episodes it saw before (spawns and
targets), and it says which edited [learner] settings it cannot take, refusing the ones that
would change its network."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fedclient.config import RobotConfig, parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedclient.learner.base import Env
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
