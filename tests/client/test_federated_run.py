"""The federated loop for real: fedserver + fedclient processes on the PyBullet task over gRPC,
and a robot that crashes after pushing and resumes from its checkpoint."""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedclient.hooks import Hooks
from fedclient.learner.ddqn import DQNLearner
from fedclient.model_io import load_model
from fedserver.process import ServerProcess
from fedserver.store import StateStore
from fedsim.hooks import straggler

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def _robot_toml(path: Path, rid: str, seed: int, port: int) -> None:
    path.write_text(
        f'[robot]\nid = "{rid}"\nseed = {seed}\nout = "out/{rid}"\n'
        f'[server]\naddress = "127.0.0.1:{port}"\ntoken_file = "{rid}.token"\n'
        "[train]\nepisodes_per_round = 3\neval_episodes = 2\nmax_episode_steps = 40\n"
        f"[learner]\nseed = {seed}\nburn_in = 64\n"
        '[bridge]\ntype = "sim"\nlayout = "default"\n'
    )


def _cli(tmp_path: Path, *args: str) -> None:
    subprocess.run([sys.executable, "-m", *args], env=ENV, cwd=tmp_path, check=True)


@pytest.mark.slow
def test_server_and_two_robot_processes_federate(tmp_path: Path) -> None:
    # Prepare: the operator's set-up (a token per robot, the initial model), then a fedserver
    # process for 3 rounds of 2 robots
    state = str(tmp_path / "state")
    for rid in ("alpha", "beta"):
        _cli(tmp_path, "fedserver.cli", "robots", "add", rid, "--state-dir", state,
             "--token-file", f"{rid}.token")  # fmt: skip
    _robot_toml(tmp_path / "alpha.toml", "alpha", 1, 1)
    _cli(tmp_path, "fedclient.cli", "init-model", "--config", "alpha.toml", "--out", "init.npz")
    logs = contextlib.ExitStack()
    server = ServerProcess(
        ["--listen", "127.0.0.1:0", "--rounds", "3", "--min-clients", "2",
         "--state-dir", state, "--initial-model", str(tmp_path / "init.npz"),
         "--exit-when-done"],
        log=tmp_path / "server.log", port_file=tmp_path / "port",
    )  # fmt: skip
    try:
        port = server.start()
        robots = []
        for i, rid in enumerate(["alpha", "beta"]):
            _robot_toml(tmp_path / f"{rid}.toml", rid, i + 1, port)
            robots.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "fedclient.cli",
                        "run",
                        "--config",
                        str(tmp_path / f"{rid}.toml"),
                    ],
                    env=ENV,
                    cwd=tmp_path,
                    stdout=subprocess.PIPE,
                    stderr=logs.enter_context(open(tmp_path / f"{rid}.log", "wb")),  # noqa: SIM115
                )
            )
        # Execute
        codes = [r.wait(timeout=300) for r in robots]
        assert server.proc is not None
        server_code = server.proc.wait(timeout=60)
    finally:
        server.kill()
        for p in locals().get("robots", []):
            if p.poll() is None:
                p.kill()
        logs.close()
    # Assert: both finished, the server produced 3 versions from the operator's initial
    # model, and both hold the same final model
    assert codes == [0, 0], (tmp_path / "alpha.log").read_text()[-2000:]
    assert server_code == 0
    store = StateStore(tmp_path / "state")
    assert store.latest_version() == 3
    final = store.load_model(3)
    initial = store.load_model(0)
    store.close()
    assert list(initial) == list(load_model(tmp_path / "init.npz"))
    a = load_model(tmp_path / "out" / "alpha" / "model.npz")
    b = load_model(tmp_path / "out" / "beta" / "model.npz")
    for name, array in final.items():
        np.testing.assert_array_equal(a[name], array)
        np.testing.assert_array_equal(b[name], array)
    log = (tmp_path / "server.log").read_text()
    assert log.count("event=aggregated") == 3 and "missed=-" in log
    assert (tmp_path / "out" / "alpha" / "eval.jsonl").read_text().count("\n") == 2


@pytest.mark.asyncio
async def test_robot_crashing_after_push_resumes_without_double_submitting(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: an in-process server (1 round, 2 robots); robot "a" runs the real loop
    # (norm_bound off: b's stand-in update, +1 on every weight, is far longer than a's)
    async with server_factory(rounds=1, min_clients=2, norm_bound=0) as srv:
        cfg = parse_robot_config(
            {
                "robot": {"id": "a", "seed": 1, "out": str(tmp_path / "a")},
                "server": {
                    "address": srv.target,
                    "retry_max_elapsed": 10.0,
                    "token_file": str(srv.token_file("a")),
                },
                "train": {"episodes_per_round": 2, "eval_episodes": 1},
                "learner": {"burn_in": 64},
            }
        )
        b = srv.client("b")
        await b.join()
        env: Any = make_env(cfg)
        try:
            first = FederatedRun(cfg, tmp_path / "a", env)
            await srv.publish_initial(first.learner.get_weights())
            task = asyncio.create_task(first.run())
            for _ in range(600):  # until a's update is accepted (bounded: 60 s)
                if srv.coordinator.status().pending_updates == 1:
                    break
                await asyncio.sleep(0.1)
            # Execute: "crash" robot a after its push, before anything else is saved
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            resumed = FederatedRun(cfg, tmp_path / "a", env)
            assert resumed.state.pending is not None and resumed.state.held_version == 0
            pushed = load_model(tmp_path / "a" / resumed.state.pending.file)
            resumed_task = asyncio.create_task(resumed.run())
            await asyncio.sleep(0.5)
            g0 = await b.wait_for_model(-1, timeout=10)
            b_weights = {k: v + np.float32(1.0) for k, v in g0.weights.items()}
            await b.push(b_weights, base_version=0, num_samples=10)
            final = await asyncio.wait_for(resumed_task, 60)
        finally:
            env.close()
            await b.close()
        rows = srv.store._db.execute(
            "SELECT client_id FROM updates WHERE applied_version = 1"
        ).fetchall()
    # Assert: a counted once; version 1 is the mean of a's one update and b's
    assert sorted(r[0] for r in rows) == ["a", "b"]
    for name in final:
        np.testing.assert_allclose(
            final[name], (pushed[name] + b_weights[name]) / 2, rtol=1e-5, atol=1e-6
        )


@pytest.mark.asyncio
async def test_fedprox_mu_is_announced_and_applied_by_the_robot(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: a fedprox server (mu 0.05) and a robot's federated loop state
    cfg = parse_robot_config(
        {
            "robot": {"id": "p", "out": str(tmp_path / "p")},
            "train": {"episodes_per_round": 1},
            "learner": {"burn_in": 64},
        }
    )
    env: Any = make_env(cfg)
    async with server_factory(
        rounds=1, strategy="fedprox", strategy_params={"proximal_mu": 0.05}
    ) as srv:
        client = srv.client("p")
        try:
            # Execute
            info = await client.join()
            run = FederatedRun(cfg, tmp_path / "p", env)
            global_weights = run.learner.get_weights()
            run._train_round(0, global_weights, info.strategy_config["proximal_mu"])
            assert isinstance(run.learner, DQNLearner)
            anchor, mu = run.learner.agent.proximal_anchor
        finally:
            env.close()
            await client.close()
    # Assert: the robot trains with the proximal term anchored at the global model
    assert info.strategy == "fedprox" and info.strategy_config == {"proximal_mu": 0.05}
    assert mu == 0.05 and anchor is not None
    for name, array in global_weights.items():
        np.testing.assert_array_equal(np.asarray(anchor[name]), array)


SLOW = Hooks(wrap_training_env=straggler(0.5))
"""fedsim's straggler hook: 0.5 s more per training episode."""


def _slow_robot(tmp_path: Path, srv: Any, **server: Any) -> Any:
    """A robot whose round would take 200 episodes x 0.5 s (run with the hooks ``SLOW``)."""
    return parse_robot_config(
        {
            "robot": {"id": "slow", "seed": 1, "out": str(tmp_path / "slow")},
            "server": {
                "address": srv.target,
                "token_file": str(srv.token_file("slow")),
                **server,
            },
            "train": {"episodes_per_round": 200, "eval_episodes": 1},
            "learner": {"burn_in": 64},
        }
    )


@pytest.mark.asyncio
async def test_straggler_abandons_its_round_when_the_run_completes_without_it(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: an async server that completes after one update, the slow robot, and a fast
    # client that provides the one update
    async with server_factory(rounds=1, strategy="fedasync") as srv:
        cfg = _slow_robot(tmp_path, srv, status_poll=0.2)
        fast = srv.client("fast")
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "slow", env, SLOW)
            await srv.publish_initial(run.learner.get_weights())
            task = asyncio.create_task(run.run())
            await fast.join()
            g0 = await fast.wait_for_model(-1, timeout=30)
            for _ in range(100):  # let the slow robot start its round (bounded: 10 s)
                if run.state.round >= 1:
                    break
                await asyncio.sleep(0.1)
            pushed = {k: v + np.float32(0.5) for k, v in g0.weights.items()}
            # Execute: the fast client's update completes the run
            await fast.push(pushed, base_version=0, num_samples=10)
            final = await asyncio.wait_for(task, 60)
        finally:
            env.close()
            await fast.close()
        final_v1 = srv.store.load_model(1)
        rows = srv.store._db.execute(
            "SELECT client_id FROM updates WHERE base_version >= 0"
        ).fetchall()
    # Assert: the straggler stopped early, pushed nothing, and holds the final model
    assert [r[0] for r in rows] == ["fast"]  # (the operator's initial model has base -1)
    trained = (tmp_path / "slow" / "train.jsonl").read_text().count("\n")
    assert 1 <= trained < 200
    assert run.state.pending is None
    assert not list((tmp_path / "slow").glob("pending_update*.npz"))
    for name, array in final_v1.items():
        np.testing.assert_array_equal(final[name], array)


@pytest.mark.asyncio
async def test_cancelled_robot_stops_training_at_its_next_step(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: the slow robot, in its first round
    log = tmp_path / "slow" / "train.jsonl"
    async with server_factory(rounds=1) as srv:
        cfg = _slow_robot(tmp_path, srv)
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "slow", env, SLOW)
            await srv.publish_initial(run.learner.get_weights())
            task = asyncio.create_task(run.run())
            for _ in range(100):  # until its round has started (bounded: 10 s)
                if run.state.round >= 1:
                    break
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)
            # Execute: Ctrl-C, as it reaches the robot's event loop
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            await asyncio.sleep(0.5)  # (the step in progress ends)
            steps = run.learner.agent.steps  # type: ignore[attr-defined]
            await asyncio.sleep(1.5)
            later = run.learner.agent.steps  # type: ignore[attr-defined]
        finally:
            env.close()
    # Assert: the training thread took no step after the one in progress, and the round is
    # not recorded, in the checkpoint's state or in train.jsonl
    assert steps > 0 and later == steps
    assert run.state.round == 0
    assert not log.exists() or log.read_text().strip() == ""
