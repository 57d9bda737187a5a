"""fedsim's experiments as hooks of the robot's loop: Byzantine updates and straggler delays."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.config import load_robot_config, parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedclient.hooks import Hooks
from fedclient.learner import Weights, make_learner
from fedclient.model_io import load_model
from fedserver.auth import CredentialDB
from fedserver.process import ServerProcess
from fedserver.store import StateStore
from fedsim import hooks

BASE: Weights = {"w": np.array([1.0, 2.0, 3.0], np.float32), "b": np.array([0.5], np.float32)}
TRAINED: Weights = {"w": np.array([2.0, 2.0, 1.0], np.float32), "b": np.array([1.5], np.float32)}


def _attack(kind: str, **kwargs: Any) -> Any:
    defaults: dict[str, Any] = {
        "scale": 10.0,
        "rng": np.random.default_rng(0),
        "fresh": lambda: {k: np.full_like(v, 7.0) for k, v in BASE.items()},
    }
    return hooks.attack(kind, **{**defaults, **kwargs})


def test_an_honest_robot_has_no_transform() -> None:
    assert _attack("none") is None
    with pytest.raises(ValueError, match="attack must be one of"):
        _attack("evil")


@pytest.mark.parametrize(
    ("kind", "expected"),
    [
        ("sign_flip", {"w": [0.0, 2.0, 5.0], "b": [-0.5]}),  # base - delta
        ("scale", {"w": [11.0, 2.0, -17.0], "b": [10.5]}),  # base + 10 delta
        ("random", {"w": [7.0, 7.0, 7.0], "b": [7.0]}),  # a freshly initialised network
    ],
)
def test_byzantine_updates(kind: str, expected: dict[str, list[float]]) -> None:
    sent = _attack(kind)(TRAINED, BASE)
    assert {k: v.tolist() for k, v in sent.items()} == expected
    assert all(sent[k].dtype == np.float32 for k in sent)


def test_noise_and_nan_updates() -> None:
    # noise: the trained weights plus N(0, (scale * std(delta))^2), reproducible from the rng
    first = _attack("noise", rng=np.random.default_rng(3))(TRAINED, BASE)
    again = _attack("noise", rng=np.random.default_rng(3))(TRAINED, BASE)
    assert all(np.array_equal(first[k], again[k]) for k in first)
    spread = 10.0 * float(np.std(TRAINED["w"] - BASE["w"]))
    assert 0 < float(np.max(np.abs(first["w"] - TRAINED["w"]))) < 6 * spread
    nan = _attack("nan")(TRAINED, BASE)
    assert all(np.isnan(v).all() for v in nan.values())


def test_a_straggler_waits_after_each_episode_and_only_then(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Prepare: count the sleeps instead of sleeping
    slept: list[float] = []
    monkeypatch.setattr("fedsim.hooks.time.sleep", slept.append)
    cfg = parse_robot_config({"train": {"max_episode_steps": 5}})
    env = make_env(cfg)
    wrapped = hooks.straggler(0.25)
    assert wrapped is not None and hooks.straggler(0.0) is None
    slow = wrapped(env)
    try:
        # Execute: two episodes of at most 5 steps (the time limit inside the wrapper)
        for seed in (0, 1):
            slow.reset(seed=seed)
            done, steps = False, 0
            while not done:
                _, _, terminated, truncated, _ = slow.step(1)  # turn on the spot
                done, steps = terminated or truncated, steps + 1
                assert len(slept) == (seed if not done else seed + 1)
            assert steps == 5
    finally:
        slow.close()
    assert slept == [0.25, 0.25]


def test_the_loop_sends_what_the_update_hook_makes_of_its_training(tmp_path: Path) -> None:
    # Prepare: a sign-flipping robot's loop, its round trained from a known global model
    cfg = parse_robot_config(
        {
            "robot": {"id": "byz", "out": str(tmp_path / "byz")},
            "train": {"episodes_per_round": 4, "max_episode_steps": 30},
            "learner": {"burn_in": 4, "batch_size": 4, "learn_every": 1},
        }
    )
    flip = _attack("sign_flip")
    env: Any = make_env(cfg)
    try:
        run = FederatedRun(cfg, tmp_path / "byz", env, Hooks(transform_update=flip))
        base = run.learner.get_weights()
        # Execute: one round, as the loop trains it
        run._train_round(0, base, 0.0)
    finally:
        env.close()
    # Assert: the checkpointed update is base - (trained - base), not the trained model
    trained = run.learner.get_weights()
    assert run.state.pending is not None
    sent = load_model(tmp_path / "byz" / run.state.pending.file)
    assert any(not np.array_equal(trained[k], base[k]) for k in base)
    for name in base:
        np.testing.assert_allclose(sent[name], 2 * base[name] - trained[name], atol=1e-6)


@pytest.mark.slow
def test_fedsim_robot_entry_point_attacks_where_fedclient_cannot(tmp_path: Path) -> None:
    # Prepare: a real server (provisioned as an operator does: the robot's token, the initial
    # model), and a robot file a production robot could use
    db = CredentialDB(tmp_path / "state")
    (tmp_path / "byz.token").write_text(db.add("byz") + "\n")
    db.close()
    config = tmp_path / "robot.toml"

    def robot_file(address: str) -> None:
        config.write_text(
            f'[robot]\nid = "byz"\nout = "{tmp_path / "out"}"\n'
            f'[server]\naddress = "{address}"\nretry_max_elapsed = 10.0\n'
            f'token_file = "{tmp_path / "byz.token"}"\n'
            "[train]\nepisodes_per_round = 1\neval_episodes = 1\nmax_episode_steps = 20\n"
            "[learner]\nburn_in = 16\nbatch_size = 16\n"
        )

    robot_file("127.0.0.1:1")
    cfg = load_robot_config(config)
    env = make_env(cfg)
    try:
        learner = make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        )
        np.savez(tmp_path / "init.npz", **learner.get_weights())  # type: ignore[arg-type]
    finally:
        env.close()
    server = ServerProcess(
        ["--listen", "127.0.0.1:0", "--rounds", "1", "--state-dir", str(tmp_path / "state"),
         "--initial-model", str(tmp_path / "init.npz")],
        log=tmp_path / "server.log",
        port_file=tmp_path / "port",
    )  # fmt: skip
    server.start()
    robot_file(server.target)
    try:
        # Execute: the NaN attack, installed by fedsim's robot entry point
        result = subprocess.run(
            [sys.executable, "-m", "fedsim.robot", "run", "--config", str(config),
             "--attack", "nan"],
            env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
            timeout=180,
        )  # fmt: skip
    finally:
        server.kill()
    # Assert: the server refused the NaN update; the robot announced no attack, only itself
    assert result.returncode == 1, result.stderr[-2000:]
    assert "fedsim.robot: error: the federation server:" in result.stderr
    assert "NaN" in result.stderr
    store = StateStore(tmp_path / "state")
    try:
        (client,) = store.clients()
        assert client.capabilities == {"bridge": "sim", "learner": "ddqn"}
        assert store.latest_version() == 0  # only the initial model
    finally:
        store.close()
