"""PPO through the real federated loop: FedAvg and FedProx against an in-process server, on
the continuous-action navigation task, with its checkpoint and the shipped example file."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.config import load_robot_config, parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun, run_federated
from fedclient.learner import make_learner
from fedclient.model_io import load_model

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _robot(tmp_path: Path, srv: Any, rid: str) -> Any:
    return parse_robot_config(
        {
            "robot": {"id": rid, "seed": 1, "out": str(tmp_path / rid)},
            "server": {
                "address": srv.target,
                "retry_max_elapsed": 10.0,
                "status_poll": 0.5,
                "token_file": str(srv.token_file(rid)),
            },
            "train": {"episodes_per_round": 3, "eval_episodes": 2, "max_episode_steps": 30},
            "learner": {"type": "ppo", "hidden_sizes": [16], "rollout_steps": 32},
            "task": {"actions": "continuous"},
        }
    )


@pytest.mark.asyncio
@pytest.mark.parametrize("strategy", ["fedavg", "fedprox"])
async def test_ppo_federates_with_the_strategies(
    tmp_path: Path, server_factory: Any, strategy: str
) -> None:
    params = {"proximal_mu": 0.1} if strategy == "fedprox" else {}
    async with server_factory(
        rounds=2, min_clients=2, strategy=strategy, strategy_params=params
    ) as srv:
        robots = [_robot(tmp_path, srv, rid) for rid in ("p1", "p2")]
        env = make_env(robots[0])  # the operator's initial model: the robots' learner's
        try:
            learner = make_learner(
                "ppo", robots[0].learner, env.observation_space, env.action_space
            )
        finally:
            env.close()
        await srv.publish_initial(learner.get_weights())
        summaries = await asyncio.gather(
            *(asyncio.to_thread(run_federated, cfg, tmp_path / cfg.robot.id, 2) for cfg in robots)
        )
        final = srv.store.load_model(2)
    assert all(s["episodes"] == 2.0 for s in summaries)
    for rid in ("p1", "p2"):
        model = load_model(tmp_path / rid / "model.npz")
        assert "log_std" in model and "obs_norm.mean" in model
        for name, array in final.items():
            np.testing.assert_array_equal(model[name], array)
        rows = [json.loads(x) for x in (tmp_path / rid / "train.jsonl").read_text().splitlines()]
        assert [r["round"] for r in rows] == [1, 1, 1, 2, 2, 2]
        manifest = json.loads((tmp_path / rid / "checkpoint" / "run.json").read_text())
        assert (tmp_path / rid / "checkpoint" / manifest["learner"] / "ppo.pt").is_file()
    # a restart resumes the robot's place and its PPO state
    env = make_env(robots[0])
    try:
        resumed = FederatedRun(robots[0], tmp_path / "p1", env)
        assert resumed.state.round == 2 and resumed.learner.agent.episodes == 6  # type: ignore[attr-defined]
    finally:
        env.close()


def test_the_shipped_ppo_example_is_the_continuous_task() -> None:
    cfg = load_robot_config(EXAMPLES / "robot-ppo.toml")
    assert cfg.learner_type == "ppo" and cfg.task.actions == "continuous"
    sim = load_robot_config(EXAMPLES / "robot-sim.toml")
    assert (cfg.train, cfg.bridge_type, cfg.bridge_options) == (
        sim.train,
        sim.bridge_type,
        sim.bridge_options,
    )
