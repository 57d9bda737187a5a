"""The federated loop against a server that samples its robots: a robot left out of a round
trains nothing and waits for the next version; what it reports about its availability comes
from its capabilities file."""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedclient.availability import read_capabilities
from fedclient.client import FederationClient, GlobalModel, LeftOut
from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun
from fedserver.sampling import select
from fedserver.transport import FederationServicer


def _robot(tmp_path: Path, srv: Any, **server: Any) -> Any:
    return parse_robot_config(
        {
            "robot": {"id": "r", "seed": 1, "out": str(tmp_path / "r")},
            "server": {
                "address": srv.target,
                "token_file": str(srv.token_file("r")),
                "status_poll": 0.2,
                "retry_max_elapsed": 10.0,
                **server,
            },
            "train": {"episodes_per_round": 2, "eval_episodes": 1, "max_episode_steps": 40},
            "learner": {"burn_in": 64},
        }
    )


@contextlib.asynccontextmanager
async def _beside_x(
    tmp_path: Path, srv: Any, capabilities: str
) -> AsyncIterator[tuple[FederatedRun, Path, FederationClient]]:
    """Robot r's federated loop, its capabilities file first saying ``capabilities``, and a
    light robot x joined beside it: (run, the file, x)."""
    state = tmp_path / "r-state.toml"
    state.write_text(capabilities)
    cfg = _robot(tmp_path, srv, capabilities_file=str(state))
    x = srv.client("x")
    await x.join()
    env: Any = make_env(cfg)
    try:
        yield FederatedRun(cfg, tmp_path / "r", env), state, x
    finally:
        env.close()
        await x.close()


async def _started(run: FederatedRun, srv: Any) -> asyncio.Task[Any]:
    """``run.run()`` as a task, once its robot has joined the server beside one other
    (bounded: 30 s)."""
    task = asyncio.create_task(run.run())
    for _ in range(300):
        if srv.coordinator.status().registered_clients == 2:
            break
        await asyncio.sleep(0.1)
    return task


def _trained_updates(srv: Any) -> list[tuple[str, int]]:
    """(robot, base version) of every trained update the server took in, sorted."""
    rows = srv.store._db.execute(
        "SELECT client_id, base_version FROM updates WHERE base_version >= 0"
    ).fetchall()
    return sorted((str(c), int(v)) for c, v in rows)


@pytest.mark.asyncio
async def test_a_robot_left_out_of_a_round_waits_and_trains_in_the_next(
    tmp_path: Path, server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: 1 robot per round. x joins before the initial model, so round 1 is x's (r
    # joins after it opened, to a full cohort); the seed makes the draw of round 2 pick r
    seed = next(s for s in range(1000) if select("rx", 1, seed=s, round_number=2) == ["r"])
    async with server_factory(rounds=2, min_clients=1, sample=1, sample_seed=seed) as srv:
        cfg = _robot(tmp_path, srv)
        x = srv.client("x")
        await x.join()
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "r", env)
            await srv.publish_initial(run.learner.get_weights())
            with caplog.at_level(logging.INFO, logger="fedclient"):
                task = asyncio.create_task(run.run())
                for _ in range(600):  # until r says it waits (bounded: 60 s)
                    if any("not selected" in m.getMessage() for m in caplog.records):
                        break
                    await asyncio.sleep(0.1)
                waited_at = run.state.round
                # Execute: x's update closes round 1; round 2 is r's
                g0 = await x.wait_for_model(-1, timeout=10)
                x_weights = {k: v + np.float32(0.5) for k, v in g0.weights.items()}
                await x.push(x_weights, base_version=0, num_samples=10)
                final = await asyncio.wait_for(task, 120)
        finally:
            env.close()
            await x.close()
        rows = srv.store._db.execute(
            "SELECT client_id, base_version, applied_version FROM updates WHERE base_version >= 0"
        ).fetchall()
        v2 = srv.store.load_model(2)
    # Assert: r waited through round 1 without training, then trained once, on version 1
    assert waited_at == 0
    assert sorted(rows) == [("r", 1, 2), ("x", 0, 1)]
    assert run.state.round == 1 and run.state.held_version == 1
    for name, array in v2.items():
        np.testing.assert_array_equal(final[name], array)
    rounds = [m.getMessage() for m in caplog.records if "not selected" in m.getMessage()]
    assert rounds and all(m.startswith("round 1: not selected") for m in rounds)


@pytest.mark.asyncio
async def test_the_capabilities_file_reports_docking_and_undocking(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: 2 robots per round; r starts docked, so round 1 has x alone
    state = tmp_path / "r-state.toml"
    state.write_text("docked = true\nbattery = 0.9\n")
    async with server_factory(rounds=2, min_clients=1, sample=2) as srv:
        cfg = _robot(tmp_path, srv, capabilities_file=str(state))
        env: Any = make_env(cfg)
        x = srv.client("x")
        try:
            await x.join()
            run = FederatedRun(cfg, tmp_path / "r", env)
            client = run.client()
            await client.join()
            await srv.publish_initial(run.learner.get_weights())
            docked = await client.status()
            # Execute: the robot leaves its dock (its dock monitor rewrites the file)
            state.write_text("docked = false\nbattery = 0.85\n")
            await run._report_changes(client)
            undocked = await client.status()
            stored = {c.client_id: c.capabilities for c in srv.store.clients()}
            await client.close()
        finally:
            env.close()
            await x.close()
    # Assert: docked, it was left out; undocked, it filled round 1's empty place
    assert docked.not_selected and docked.cohort_size == 1
    assert not undocked.not_selected and undocked.cohort_size == 2
    assert stored["r"]["docked"] == "false" and stored["r"]["battery"] == "0.85"
    assert stored["r"]["bridge"] == "sim"


def test_capabilities_file_values_become_strings(tmp_path: Path) -> None:
    path = tmp_path / "state.toml"
    assert read_capabilities(path) == {}  # no file: nothing to report
    path.write_text('docked = false\nbattery = 0.15\ncycles = 3\nsite = "lab-2"\n')
    assert read_capabilities(path) == {
        "docked": "false",
        "battery": "0.15",
        "cycles": "3",
        "site": "lab-2",
    }
    path.write_text("[dock]\nid = 1\n")
    with pytest.raises(ValueError, match="dock must be a string, true/false or a number"):
        read_capabilities(path)
    path.write_text("docked = \n")
    with pytest.raises(ValueError, match="invalid TOML"):
        read_capabilities(path)


@pytest.mark.asyncio
async def test_a_robot_left_out_of_two_rounds_downloads_only_the_version_it_trains_on(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: 1 robot per round, drawn x, then y, then r (the seed is found for that)
    seed = next(
        s
        for s in range(5000)
        if [select("rxy", 1, seed=s, round_number=n) for n in (1, 2, 3)] == [["x"], ["y"], ["r"]]
    )
    async with server_factory(rounds=3, min_clients=1, sample=1, sample_seed=seed) as srv:
        cfg = _robot(tmp_path, srv)
        env: Any = make_env(cfg)
        others = {n: srv.client(n) for n in ("x", "y")}
        try:
            run = FederatedRun(cfg, tmp_path / "r", env)
            client = run.client()
            for c in (client, *others.values()):
                await c.join()
            await srv.publish_initial(run.learner.get_weights())
            answers: list[Any] = []
            ask = client.pull_if_selected

            async def recorded(after: int = -1, wait: float = 0.0) -> Any:
                answers.append(await ask(after, wait))
                return answers[-1]

            client.pull_if_selected = recorded  # type: ignore[method-assign,assignment]
            v0 = await client.wait_for_model(-1, timeout=10)
            # Execute: r waits for a round that selects it while x, then y, train
            waiting = asyncio.create_task(run._await_selection(client, v0))
            for name, base in (("x", 0), ("y", 1)):
                model = await others[name].wait_for_model(base - 1, timeout=10)
                await others[name].push(
                    {k: v + np.float32(0.5) for k, v in model.weights.items()},
                    base_version=model.version, num_samples=1,
                )  # fmt: skip
            chosen = await asyncio.wait_for(waiting, 60)
            await client.close()
        finally:
            env.close()
            for c in others.values():
                await c.close()
    # Assert: r was told of version 1 without its weights, and got version 2's
    assert chosen.version == 2 and not chosen.run_complete
    told = [a.version for a in answers if isinstance(a, LeftOut)]
    got = [a.version for a in answers if isinstance(a, GlobalModel)]
    assert told == [1] and got == [2], answers


@pytest.mark.asyncio
async def test_a_robot_the_next_round_leaves_out_is_sent_no_weights_of_it(
    tmp_path: Path, server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: 1 of r and x per round; the seed's draws: round 1 r, round 2 x, round 3 r.
    # The server records whose download carried which version's weights.
    seed = next(
        s
        for s in range(5000)
        if [select("rx", 1, seed=s, round_number=n) for n in (1, 2, 3)] == [["r"], ["x"], ["r"]]
    )
    who: contextvars.ContextVar[str] = contextvars.ContextVar("who")
    weights_sent: list[tuple[str, int]] = []
    resolve, encoded = FederationServicer._resolve, FederationServicer._encoded

    async def recording_resolve(self: Any, request: Any, client_id: str) -> Any:
        who.set(client_id)  # (every download, streamed or in ExchangeSmall, resolves first)
        return await resolve(self, request, client_id)

    def recording_encoded(self: Any, snapshot: Any) -> Any:
        weights_sent.append((who.get(), snapshot.version))
        return encoded(self, snapshot)

    monkeypatch.setattr(FederationServicer, "_resolve", recording_resolve)
    monkeypatch.setattr(FederationServicer, "_encoded", recording_encoded)
    async with server_factory(rounds=3, min_clients=1, sample=1, sample_seed=seed) as srv:
        cfg = _robot(tmp_path, srv)
        x = srv.client("x")
        await x.join()
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, tmp_path / "r", env)
            task = await _started(run, srv)  # (both registered before round 1 opens)
            await srv.publish_initial(run.learner.get_weights())
            # Execute: r trains round 1 and learns with its upload that round 2 is x's
            for _ in range(600):
                if srv.coordinator.status().global_version == 1 and run.state.round == 1:
                    break
                await asyncio.sleep(0.1)
            v1 = await x.wait_for_model(0, timeout=30)
            await x.push(v1.weights, base_version=1, num_samples=10)
            final = await asyncio.wait_for(task, 120)
        finally:
            env.close()
            await x.close()
        rows = _trained_updates(srv)
        v3 = srv.store.load_model(3)
    # Assert: r trained on versions 0 and 2; version 1's weights went to x alone
    assert rows == [("r", 0), ("r", 2), ("x", 1)]
    assert [v for c, v in weights_sent if c == "r"] == [0, 2, 3]
    assert ("x", 1) in weights_sent
    for name, array in v3.items():
        np.testing.assert_array_equal(final[name], array)


@pytest.mark.asyncio
async def test_a_robot_drawn_after_it_docked_trains_nothing_and_says_so(
    tmp_path: Path,
    server_factory: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    # Prepare: 1 of r and x per round, round 1 drawn r. r joins undocked, then docks just
    # after a report (the rate limit holds the next one back; 3 s here instead of 10)
    monkeypatch.setattr("fedclient.federated.REPORT_INTERVAL", 3.0)
    seed = next(s for s in range(1000) if select("rx", 1, seed=s, round_number=1) == ["r"])
    async with server_factory(rounds=1, min_clients=1, sample=1, sample_seed=seed) as srv:
        async with _beside_x(tmp_path, srv, "docked = false\n") as (run, state, x):
            with caplog.at_level(logging.INFO, logger="fedclient"):
                task = await _started(run, srv)  # (both registered before round 1 opens)
                state.write_text("docked = true\n")
                run._reported_at = time.monotonic()
                # Execute: round 1 opens with r drawn, on what it reported
                await srv.publish_initial(run.learner.get_weights())
                drawn = srv.coordinator.status().cohort_size
                for _ in range(300):  # until the server gives r's place to x (bounded: 30 s)
                    seen = await x.status()
                    if seen.state == "complete" or not seen.not_selected:
                        break
                    await asyncio.sleep(0.1)
                if seen.state != "complete":
                    v0 = await x.wait_for_model(-1, timeout=10)
                    await x.push(v0.weights, base_version=0, num_samples=10)
                final = await asyncio.wait_for(task, 60)
        rows = _trained_updates(srv)
        v1 = srv.store.load_model(1)
        stored = {c.client_id: c.capabilities for c in srv.store.clients()}
    # Assert: r drove no episode for the round; it reported the dock, and x took its place
    assert drawn == 1
    assert rows == [("x", 0)]
    assert run.state.round == 0
    assert stored["r"]["docked"] == "true"
    said = [m.getMessage() for m in caplog.records if "drawn while" in m.getMessage()]
    assert said == [
        "round 1: drawn while the capabilities file says docked: not training; "
        "reporting it to the server"
    ]
    for name, array in v1.items():
        np.testing.assert_array_equal(final[name], array)


@pytest.mark.asyncio
async def test_a_robot_that_leaves_its_dock_while_it_waits_takes_the_free_place_at_once(
    tmp_path: Path,
    server_factory: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    # Prepare: 2 robots per round; r starts docked, so round 1 opens with x and a free place.
    # r's long-polls last 300 s here (20 s in use): only its checks of the file while it
    # waits, and the server ending its wait, can bring it into the round sooner
    monkeypatch.setattr("fedclient.federated._SELECTION_POLL", 300.0)
    async with server_factory(rounds=1, min_clients=1, sample=2, max_wait=300.0) as srv:
        async with _beside_x(tmp_path, srv, "docked = true\n") as (run, state, x):
            with caplog.at_level(logging.INFO, logger="fedclient"):
                task = await _started(run, srv)  # (both registered before round 1 opens)
                await srv.publish_initial(run.learner.get_weights())
                for _ in range(300):  # until r says it waits (bounded: 30 s)
                    if any("not selected" in m.getMessage() for m in caplog.records):
                        break
                    await asyncio.sleep(0.1)
                await asyncio.sleep(0.5)  # (r's long-poll is on the server)
                # Execute: r leaves its dock (its dock monitor rewrites the file)
                state.write_text("docked = false\n")
                for _ in range(600):  # until r's update for round 1 is in (bounded: 60 s)
                    if ("r", 0) in _trained_updates(srv) or task.done():
                        break
                    await asyncio.sleep(0.1)
                trained = _trained_updates(srv)
                v0 = await x.wait_for_model(-1, timeout=10)
                await x.push(v0.weights, base_version=0, num_samples=10)
                final = await asyncio.wait_for(task, 60)
        rows = _trained_updates(srv)
        v1 = srv.store.load_model(1)
    # Assert: r reported the undocking while it waited and trained round 1 in the place it
    # freed up, instead of waiting out its long-poll
    assert trained == [("r", 0)]
    assert rows == [("r", 0), ("x", 0)]
    reports = [
        m.getMessage() for m in caplog.records if "reporting to the server" in m.getMessage()
    ]
    assert reports == ["reporting to the server: {'docked': 'false'}"]
    for name, array in v1.items():
        np.testing.assert_array_equal(final[name], array)
