"""Group commit: what a power cut can take from the state directory, and how robots make up
for it (``ServerConfig.sync_updates``; the cut itself is simulated by ``tests/powercut.py``).

Under group commit a power cut may lose updates acknowledged since the last published
version, never a published version; the robot that sent a lost update sends it again and it
is taken as new. With ``sync_updates`` every acknowledged update survives the cut."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model
from live_server import LiveServer
from powercut import PowerCut

from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedclient.model_io import load_model
from fedserver.config import ServerConfig

pytestmark = pytest.mark.asyncio


def _plus(model: Model, amount: float) -> Model:
    return {k: v + np.float32(amount) for k, v in model.items()}


def _f64(array: Any) -> np.ndarray[Any, np.dtype[np.float64]]:
    return np.asarray(array, dtype=np.float64)


def _applied(srv: LiveServer, version: int) -> list[str]:
    rows = srv.store._db.execute(
        "SELECT client_id FROM updates WHERE applied_version = ?", (version,)
    ).fetchall()
    return sorted(r[0] for r in rows)


@pytest.mark.parametrize("sync_updates", [False, True], ids=["group-commit", "fsync-per-update"])
async def test_power_cut_loses_no_published_version_and_resent_updates_count_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sync_updates: bool
) -> None:
    # Prepare: 3 robots, round 1 published, round 2 half reported (a and b acknowledged)
    cut = PowerCut()
    cut.install(monkeypatch)
    config = ServerConfig(
        state_dir=tmp_path / "state",
        listen="127.0.0.1:0",
        rounds=2,
        min_clients=3,
        norm_bound=0,
        sync_updates=sync_updates,
    )
    srv = LiveServer(config)
    await srv.start()
    robots = {cid: srv.client(cid) for cid in "abc"}
    for r in robots.values():
        await r.join()
    initial = make_model(3)
    await srv.publish_initial(initial)
    for i, r in enumerate(robots.values()):
        await r.push(_plus(initial, i), base_version=0, num_samples=1, update_id=f"r1-{i}")
    v1 = await robots["a"].wait_for_model(0, timeout=10)
    acks = [
        await robots[cid].push(
            _plus(v1.weights, 1.0), base_version=1, num_samples=1, update_id=f"r2-{cid}"
        )
        for cid in "ab"
    ]
    for r in robots.values():
        await r.close()
    # Execute: the power fails (the server stops; what was never synced is gone), restart
    await srv.stop()
    lost = cut.cut(config.state_dir)
    srv = LiveServer(ServerConfig(**{**config.__dict__}))
    await srv.start()
    try:
        robots = {cid: srv.client(cid) for cid in "abc"}
        status = {cid: await robots[cid].status() for cid in "ab"}
        again = [
            await robots[cid].push(
                _plus(v1.weights, 1.0), base_version=1, num_samples=1, update_id=f"r2-{cid}"
            )
            for cid in "ab"
        ]
        await robots["c"].push(_plus(v1.weights, 4.0), base_version=1, num_samples=1)
        v2 = await robots["a"].wait_for_model(1, timeout=10)
        applied = _applied(srv, 2)
        for r in robots.values():
            await r.close()
    finally:
        await srv.stop()
    # Assert: version 1 survived intact; the acknowledged updates survived the cut only with
    # sync_updates, and without it the robots' re-sends were taken as new; each counted once
    assert all(a.global_version == 1 for a in acks)
    assert status["a"].global_version == 1
    np.testing.assert_allclose(
        _f64(v1.weights["fc1.bias"]), _f64(initial["fc1.bias"]) + 1, rtol=1e-6
    )
    if sync_updates:
        assert lost == [] and all(s.reported_this_round for s in status.values())
        assert all(a.duplicate for a in again)
    else:
        assert lost == ["updates/r2-a.fedrlt", "updates/r2-b.fedrlt"]
        assert not any(s.reported_this_round for s in status.values())
        assert not any(a.duplicate for a in again)
    assert applied == ["a", "b", "c"]
    np.testing.assert_allclose(
        _f64(v2.weights["fc1.bias"]), _f64(v1.weights["fc1.bias"]) + 2.0, rtol=1e-6
    )


@pytest.mark.parametrize("sync_updates", [False, True], ids=["group-commit", "fsync-per-update"])
async def test_updates_are_fsynced_with_their_version_or_each_before_its_ack(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch, sync_updates: bool
) -> None:
    # Prepare: the recording file layer, a server of 2 robots
    cut = PowerCut()
    cut.install(monkeypatch)
    async with server_factory(rounds=1, min_clients=2, sync_updates=sync_updates) as srv:
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        initial = make_model(5)
        await srv.publish_initial(initial)
        # Execute: a's upload, then b's, which completes the round
        start = len(cut.fsynced)
        await a.push(_plus(initial, 1.0), base_version=0, num_samples=1, update_id="ua")
        after_a = cut.fsynced[start:]
        await b.push(_plus(initial, 2.0), base_version=0, num_samples=1, update_id="ub")
        await a.wait_for_model(0, timeout=10)
        after_b = cut.fsynced[start + len(after_a) :]
        await a.close()
        await b.close()

    # Assert: group commit fsyncs no update on its own, and version 1 once before publishing
    def files(names: list[str]) -> list[str]:
        return [n.lstrip(".").split(".fedrlt")[0] for n in names]

    if sync_updates:
        assert files(after_a) == ["ua"] and files(after_b) == ["ub", "v00000001"]
    else:
        assert files(after_a) == [] and files(after_b) == ["v00000001"]


async def test_robot_resends_an_update_the_server_lost_in_a_power_cut(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a group-commit server (1 round, 2 robots); robot "a" runs the real loop
    # (norm_bound off: b's stand-in update, +1 on every weight, is far longer than a's)
    cut = PowerCut()
    cut.install(monkeypatch)
    config = ServerConfig(
        state_dir=tmp_path / "state", listen="127.0.0.1:0", rounds=1, min_clients=2, norm_bound=0
    )
    srv = LiveServer(config)
    await srv.start()
    cfg = parse_robot_config(
        {
            "robot": {"id": "a", "seed": 1, "out": str(tmp_path / "a")},
            "server": {
                "address": srv.target,
                "retry_max_elapsed": 20.0,
                "status_poll": 0.3,
                "token_file": str(srv.token_file("a")),
            },
            "train": {"episodes_per_round": 2, "eval_episodes": 1},
            "learner": {"burn_in": 64},
        }
    )
    b = srv.client("b")
    await b.join()
    env: Any = make_env(cfg)
    robot = FederatedRun(cfg, tmp_path / "a", env)
    await srv.publish_initial(robot.learner.get_weights())
    task = asyncio.create_task(robot.run())
    try:
        for _ in range(600):  # until a's update is accepted (bounded: 60 s)
            if srv.coordinator.status().pending_updates == 1:
                break
            await asyncio.sleep(0.1)
        await b.close()
        # Execute: the power fails while robot a waits for the round; the server comes back
        # on the same address
        await srv.stop()
        lost = cut.cut(config.state_dir)
        srv = LiveServer(ServerConfig(**{**config.__dict__, "listen": cfg.server.address}))
        await srv.start()
        lost_status = srv.coordinator.status()
        for _ in range(300):  # until a has sent its update again (bounded: 30 s)
            if srv.coordinator.status().pending_updates == 1:
                break
            await asyncio.sleep(0.1)
        # what a sent (its file goes once a version holds it)
        (sent,) = (tmp_path / "a").glob("pending_update-*.npz")
        pushed = load_model(sent)
        b = srv.client("b")
        g0 = await b.wait_for_model(-1, timeout=10)
        b_weights = {k: _f64(v).astype(np.float32) + 1 for k, v in g0.weights.items()}
        await b.push(b_weights, base_version=0, num_samples=10)
        final = await asyncio.wait_for(task, 60)
        applied = _applied(srv, 1)
        await b.close()
    finally:
        task.cancel()
        env.close()
        await srv.stop()
    # Assert: the cut took a's update, a sent it again by itself, version 1 is the mean of it
    # and b's
    assert lost and lost_status.pending_updates == 0
    assert applied == ["a", "b"]
    for name in final:
        np.testing.assert_allclose(
            final[name], (pushed[name] + b_weights[name]) / 2, rtol=1e-5, atol=1e-6
        )
