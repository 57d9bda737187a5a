"""The example learner of docs/LEARNERS.md, run through the real federated loop and registry.

The code block is taken from the document itself, so the documentation cannot drift from what
works: it is registered through a ``fedrl.learners`` entry point, chosen with
``[learner] type = "reinforce"``, and federated against a real in-process gRPC server.
"""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun, run_federated
from fedclient.learner import (
    Learner,
    ProximalLearner,
    learner_class,
    make_learner,
    registered_learners,
)
from fedclient.model_io import load_model

DOC = Path(__file__).resolve().parents[2] / "docs" / "LEARNERS.md"


@pytest.fixture
def example(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The document's learner as module ``reinforce_example``, installed as a plugin."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    (code,) = [b for b in blocks if "class Reinforce" in b]
    plugins = tmp_path / "plugins"
    dist = plugins / "reinforce_example-1.0.dist-info"
    dist.mkdir(parents=True)
    (plugins / "reinforce_example.py").write_text(code)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: reinforce-example\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[fedrl.learners]\n"
        "reinforce = reinforce_example:Reinforce\n"
        "ddqn = reinforce_example:Reinforce\n"
        "broken = reinforce_example:ReinforceConfig\n"
    )
    monkeypatch.syspath_prepend(str(plugins))
    return tmp_path


def _robot(tmp_path: Path, srv: Any, **learner: Any) -> Any:
    return parse_robot_config(
        {
            "robot": {"id": "rl", "seed": 1, "out": str(tmp_path / "rl")},
            "server": {
                "address": srv.target,
                "retry_max_elapsed": 10.0,
                "status_poll": 0.5,
                "token_file": str(srv.token_file("rl")),
            },
            "train": {"episodes_per_round": 3, "eval_episodes": 2, "max_episode_steps": 40},
            "learner": {"type": "reinforce", "hidden": 16, **learner},
        }
    )


@pytest.mark.asyncio
async def test_the_documented_learner_federates_through_the_real_loop(
    example: Path, server_factory: Any
) -> None:
    out = example / "rl"
    # Prepare: a 2-round server and a robot whose [learner] is the document's learner
    async with server_factory(rounds=2, min_clients=1) as srv:
        cfg = _robot(example, srv, learning_rate=0.05)
        assert cfg.learner_type == "reinforce" and cfg.learner.hidden == 16
        env = make_env(cfg)  # the operator's initial model: the learner's initial network
        try:
            learner = make_learner(
                cfg.learner_type, cfg.learner, env.observation_space, env.action_space
            )
        finally:
            env.close()
        await srv.publish_initial(learner.get_weights())
        # Execute: fedclient run's whole path (join, rounds, checkpoints, final evaluation)
        summary = await asyncio.to_thread(run_federated, cfg, out, 2)
        versions = [srv.store.load_model(v) for v in range(3)]
        rows = srv.store._db.execute("SELECT metrics FROM updates WHERE base_version >= 0")
        metrics = [json.loads(r[0]) for r in rows.fetchall()]
    # Assert: two rounds trained and aggregated; the robot holds the final global model
    assert summary["episodes"] == 2.0
    final = load_model(out / "model.npz")
    assert sorted(final) == ["0.bias", "0.weight", "2.bias", "2.weight"]
    for name, array in versions[2].items():
        np.testing.assert_array_equal(final[name], array)
    assert any(not np.array_equal(versions[0][n], versions[1][n]) for n in final)  # it learned
    train = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
    assert [r["round"] for r in train] == [1, 1, 1, 2, 2, 2]
    assert all(isinstance(r["loss"], float) for r in train)  # the learner's own figure
    assert len(metrics) == 2 and set(metrics[0]) == {"mean_return", "success_rate"}
    # the loop's checkpoint names the directory the learner saved into; a restart resumes
    manifest = json.loads((out / "checkpoint" / "run.json").read_text())
    assert (out / "checkpoint" / manifest["learner"] / "state.pt").is_file()
    env = make_env(cfg)
    try:
        resumed = FederatedRun(cfg, out, env)
        assert (resumed.state.round, resumed.state.held_version) == (2, 1)
    finally:
        env.close()


@pytest.mark.asyncio
async def test_a_learner_without_fedprox_refuses_a_fedprox_server(
    example: Path, server_factory: Any
) -> None:
    async with server_factory(rounds=1, strategy="fedprox") as srv:
        cfg = _robot(example, srv)
        env = make_env(cfg)
        try:
            run = FederatedRun(cfg, example / "rl", env)
            assert isinstance(run.learner, Learner)
            assert not isinstance(run.learner, ProximalLearner)
            with pytest.raises(ValueError, match=r"asks for FedProx.*'reinforce' does not"):
                await run.run()
        finally:
            env.close()


def test_entry_points_extend_the_registry_built_ins_first(example: Path) -> None:
    learners = registered_learners()
    assert next(iter(learners)) == "ddqn"
    assert learners["ddqn"] == "fedclient.learner.ddqn:DQNLearner"
    assert learners["reinforce"] == "reinforce_example:Reinforce"
    with pytest.raises(ValueError, match=r"'broken'.*is not a learner class"):
        learner_class("broken")
    with pytest.raises(ValueError, match=r"unknown learner 'nope'.*fedrl.learners"):
        learner_class("nope")


def test_its_options_are_checked_like_every_section(example: Path) -> None:
    with pytest.raises(ValueError, match=r"\[learner\]: unknown option 'hiden'"):
        parse_robot_config({"learner": {"type": "reinforce", "hiden": 3}})
