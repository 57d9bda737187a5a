"""The robot side under a hostile or broken federation: oversized and poisoned models,
refusals that must not crash-loop, credentials, and the pending update's durability."""

from __future__ import annotations

import asyncio
import logging
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.client import InvalidRequestError
from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedclient.model_io import load_model, save_model
from fedclient.run_state import PendingUpdate

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def _cfg(tmp_path: Path, srv: Any, rid: str = "a", **train: Any) -> Any:
    return parse_robot_config(
        {
            "robot": {"id": rid, "seed": 1, "out": str(tmp_path / rid)},
            "server": {
                "address": srv.target,
                "token_file": str(srv.token_file(rid)),
                "retry_max_elapsed": 10.0,
            },
            "train": {"episodes_per_round": 2, "eval_episodes": 1, **train},
            "learner": {"burn_in": 64},
        }
    )


async def test_a_download_larger_than_expected_is_refused_at_once(server_factory: Any) -> None:
    async with server_factory() as srv:
        await srv.publish_initial({"w": np.zeros(1 << 16, np.float32)})  # 256 KiB
        client = srv.client("a", max_model_bytes=1 << 16)
        started = asyncio.get_running_loop().time()
        with pytest.raises(InvalidRequestError, match="more than this robot accepts"):
            await client.pull(-1)
        elapsed = asyncio.get_running_loop().time() - started
        await client.close()
    assert elapsed < 2.0  # refused, not retried


async def test_the_robot_caps_downloads_at_twice_its_own_model(
    server_factory: Any, tmp_path: Path
) -> None:
    async with server_factory() as srv:
        env: Any = make_env(_cfg(tmp_path, srv))
        try:
            run = FederatedRun(_cfg(tmp_path, srv), tmp_path / "a", env)
            own = sum(w.nbytes for w in run.learner.get_weights().values())
            client = run.client()
        finally:
            env.close()
        await client.close()
    assert own < client.max_model_bytes <= 2 * own + 4096


async def test_a_poisoned_model_is_refused_and_the_robot_keeps_its_own(
    server_factory: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: version 0 is finite but poisoned (1e30 weights: NaN Q-values); a helper
    # client's update then makes version 1 a usable model; the robot runs the real loop
    # (round_deadline: a round waits for every registered robot, this one sits out round 1)
    async with server_factory(rounds=2, min_clients=1, round_deadline=1.0, norm_bound=0) as srv:
        cfg = _cfg(tmp_path, srv)
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "a", env)
            own = run.learner.get_weights()
            await srv.publish_initial({k: np.full_like(v, 1e30) for k, v in own.items()})
            with caplog.at_level(logging.INFO, logger="fedclient"):
                task = asyncio.create_task(run.run())
                for _ in range(100):  # until the robot has looked at version 0 (10 s)
                    if run.state.held_version == 0:
                        break
                    await asyncio.sleep(0.1)
                before = run.learner.get_weights()
                async with srv.client("helper") as helper:
                    await helper.join()
                    await helper.push(own, base_version=0, num_samples=1)
                final = await asyncio.wait_for(task, 120)
        finally:
            env.close()
    refusals = [r.getMessage() for r in caplog.records if "refusing global model" in r.getMessage()]
    # Assert: version 0 was refused (the robot kept its own weights, trained on nothing),
    # version 1 was used, and the run finished with a usable model
    assert len(refusals) == 1 and "version 0" in refusals[0] and "non-finite" in refusals[0]
    for name, array in own.items():
        np.testing.assert_array_equal(before[name], array)
    assert all(np.isfinite(a).all() for a in final.values())
    assert run.check.problem(final) is None


@pytest.mark.parametrize("answer", ["duplicate", "invalid"])
async def test_a_refused_pending_update_is_dropped_not_sent_again_on_restart(
    server_factory: Any, tmp_path: Path, answer: str, caplog: pytest.LogCaptureFixture
) -> None:
    async with server_factory(rounds=1, min_clients=2) as srv:
        cfg = _cfg(tmp_path, srv)
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "a", env)
            weights = run.learner.get_weights()
            await srv.publish_initial(weights)
            # the robot crashed with an update the server will refuse: another update of
            # this robot already counts for the round, or the update no longer fits
            if answer == "duplicate":
                async with srv.client("a") as other:
                    await other.join()
                    await other.push(weights, base_version=0, num_samples=1, update_id="first")
            else:
                weights = {**weights, "extra": np.zeros(3, np.float32)}
            save_model(tmp_path / "a" / "pending_update.npz", weights)
            run.state = replace(
                run.state,
                held_version=0,
                pending=PendingUpdate(id="second", base=0, samples=5, metrics={}),
            )
            run._checkpoint()
            # Execute: resume; the push is refused
            resumed = FederatedRun(cfg, tmp_path / "a", env)
            async with resumed.client() as client:
                await client.join()
                with caplog.at_level(logging.WARNING, logger="fedclient"):
                    if answer == "duplicate":  # nothing wrong with the robot: it carries on
                        assert await resumed._push_pending(client)
                    else:  # a fault of the robot's: reported (fedclient exits 1)...
                        with pytest.raises(InvalidRequestError, match="tensor names differ"):
                            await resumed._push_pending(client)
            again = FederatedRun(cfg, tmp_path / "a", env)  # ...and a restart trains afresh
        finally:
            env.close()
    said = "did not take the update" if answer == "duplicate" else "refused the update"
    assert any(said in r.getMessage() for r in caplog.records)
    assert resumed.state.pending is None and again.state.pending is None
    assert not (tmp_path / "a" / "pending_update.npz").exists()


def test_the_pending_update_is_durable_before_the_checkpoint_names_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = parse_robot_config(
        {
            "robot": {"id": "a", "out": str(tmp_path / "a")},
            "train": {"episodes_per_round": 1},
            "learner": {"burn_in": 64},
        }
    )
    env: Any = make_env(cfg)
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    try:
        run = FederatedRun(cfg, tmp_path / "a", env)
        monkeypatch.setattr(os, "fsync", fsync)
        run._train_round(0, run.learner.get_weights(), 0.0)
    finally:
        env.close()
    pending = [i for i, p in enumerate(synced) if "pending_update" in Path(p).name]
    manifest = [i for i, p in enumerate(synced) if Path(p).parent.name == "checkpoint"]
    assert pending and manifest, synced
    assert max(pending) < min(manifest)  # file (and its directory) first, then the checkpoint
    assert run.state.pending is not None
    saved = load_model(tmp_path / "a" / run.state.pending.file)
    assert saved.keys() == run.learner.get_weights().keys()


def test_a_refused_credential_is_a_clear_error_not_a_traceback(tmp_path: Path) -> None:
    port_file = tmp_path / "port"
    server = subprocess.Popen(
        [sys.executable, "-m", "fedserver.cli", "--listen", "127.0.0.1:0", "--state-dir",
         str(tmp_path / "state"), "--port-file", str(port_file)],
        env=ENV, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        for _ in range(400):
            if port_file.exists():
                break
            time.sleep(0.05)
        port = port_file.read_text().strip()
        (tmp_path / "robot.toml").write_text(
            f'[robot]\nid = "r"\nout = "out"\n[server]\naddress = "127.0.0.1:{port}"\n'
            "[learner]\nburn_in = 64\n"
        )
        result = subprocess.run(
            [sys.executable, "-m", "fedclient.cli", "run", "--config", "robot.toml"],
            cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        server.terminate()
        server.wait(timeout=15)
    assert result.returncode == 1
    assert "no credential" in result.stderr and "Traceback" not in result.stderr


def test_plaintext_to_a_network_address_needs_insecure(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"refusing a plaintext connection to fleet\.lan:50051"):
        parse_robot_config({"server": {"address": "fleet.lan:50051"}})
    ok = parse_robot_config({"server": {"address": "fleet.lan:50051", "tls_ca": "ca.pem"}})
    assert ok.server.tls_ca == "ca.pem"
    assert parse_robot_config({"server": {"address": "10.0.0.2:1", "insecure": True}})
    with pytest.raises(ValueError, match="tls_cert and tls_key go together"):
        parse_robot_config({"server": {"tls_ca": "a", "tls_cert": "c.pem"}})
    with pytest.raises(ValueError, match="cannot read credential file"):
        parse_robot_config({"server": {"token_file": str(tmp_path / "none")}}).credentials()
