"""Whole multi-round runs under faults: the server SIGKILLed at random moments, and a proxy
delaying, resetting and black-holing the robots' connections. Every run completes, and every
update acknowledged to a robot is applied exactly once, which is checked version by version
against the weights: each robot adds its own constant to the model it was given, so version
``v`` must be version ``v - 1`` plus the mean of the constants of the updates the database
says were folded into it."""

from __future__ import annotations

import asyncio
import itertools
import random
import socket
from pathlib import Path
from typing import Any

import numpy as np
from faultproxy import FaultProxy
from fed_helpers import Model, make_model

from fedclient.client import (
    ClientCredentials,
    FederationClient,
    RetryPolicy,
    StaleUpdateError,
)
from fedserver.config import Limits
from fedserver.store import StateStore

STEP = {"r0": 0.01, "r1": 0.02, "r2": 0.03}
"""What each robot adds to every weight of the model it trains on."""


async def _robot(
    cid: str,
    target: str,
    credentials: ClientCredentials,
    acked: set[str],
    train: float = 0.3,
    **kwargs: Any,
) -> int:
    """Train (``train`` seconds) round after round, every retry idempotent, until the run
    completes."""
    client = FederationClient(
        target,
        cid,
        credentials=credentials,
        retry=RetryPolicy(initial=0.05, max_delay=0.5, max_elapsed=60),
        **kwargs,
    )
    async with client:
        await client.join()
        held = -1
        while True:
            model = await client.wait_for_model(held, timeout=90, poll=1.0)
            if model.run_complete:
                await client.leave("done")
                return model.version
            await asyncio.sleep(train)
            trained = {
                k: np.asarray(v, np.float32) + np.float32(STEP[cid])
                for k, v in model.weights.items()
            }
            uid = f"{cid}-v{model.version}"
            try:
                await client.push(trained, base_version=model.version, num_samples=1, update_id=uid)
                acked.add(uid)
            except StaleUpdateError:
                pass  # (a round closed without it; not acknowledged)
            held = model.version


def _check_exactly_once(state: Path, initial: Model, rounds: int, acked: set[str]) -> None:
    store = StateStore(state)
    try:
        rows = store._db.execute("SELECT update_id, client_id, applied_version FROM updates")
        applied: dict[int, list[str]] = {}
        where = {}
        for uid, cid, version in rows:
            where[uid] = version
            if cid in STEP:
                applied.setdefault(int(version), []).append(cid)
        assert store.latest_version() == rounds
        assert all(where.get(uid, -1) >= 1 for uid in acked), "an acknowledged update was lost"
        previous = initial
        for version in range(1, rounds + 1):
            clients = applied[version]
            assert len(clients) == len(set(clients)) == 3  # (min_clients 3: all of them)
            model = store.load_model(version)
            step = np.float32(np.mean([STEP[c] for c in clients]))
            for name, array in model.items():
                expected = np.asarray(previous[name], np.float32) + step
                np.testing.assert_allclose(np.asarray(array, np.float32), expected, atol=2e-6)
            previous = model
    finally:
        store.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_sigkill_at_random_moments_of_a_multi_round_run(
    server_process: Any, tmp_path: Path
) -> None:
    # Prepare: a server on a fixed port (so robots find it again), 3 robots, 6 rounds
    initial = make_model(11)
    np.savez(tmp_path / "init.npz", **initial)  # type: ignore[arg-type]
    port, rounds = _free_port(), 8
    proc = server_process(
        ["--listen", f"127.0.0.1:{port}", "--state-dir", str(tmp_path / "state"),
         "--rounds", str(rounds), "--min-clients", "3", "--initial-model",
         str(tmp_path / "init.npz")]
    )  # fmt: skip
    proc.start()
    acked: set[str] = set()
    fleet = asyncio.gather(
        *(_robot(cid, proc.target, proc.credentials(cid), acked, call_timeout=5) for cid in STEP)
    )
    # Execute: kill -9 at random moments, restart at once on the same state dir and port
    rng = random.Random(12)
    kills = 0
    while not fleet.done() and kills < 5:
        await asyncio.wait([fleet], timeout=rng.uniform(0.1, 1.0))
        if fleet.done():
            break
        proc.kill()
        kills += 1
        await asyncio.to_thread(proc.start)
    finals = await asyncio.wait_for(fleet, 120)
    assert proc.terminate() == 0
    # Assert: the run completed; every acknowledged update counted exactly once
    assert kills >= 3, "the run ended before the faults it was meant to survive"
    assert finals == [rounds] * 3
    _check_exactly_once(tmp_path / "state", initial, rounds, acked)


async def test_a_run_through_delays_resets_and_half_open_connections(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare: an in-process server whose pings find a dead peer in ~2 s, behind a proxy
    initial = make_model(12)
    rounds = 6
    limits = Limits(keepalive_time=1.0, keepalive_timeout=1.0, min_ping_interval=0.5)
    async with server_factory(rounds=rounds, min_clients=3, limits=limits) as srv:
        await srv.publish_initial(initial)
        proxy = FaultProxy(srv.server.port)
        await proxy.start()
        target = f"127.0.0.1:{proxy.port}"
        acked: set[str] = set()
        fleet = asyncio.gather(
            *(
                _robot(cid, target, srv.credentials(cid), acked, call_timeout=3, keepalive=1.0)
                for cid in STEP
            )
        )

        async def chaos() -> list[str]:
            done = []
            rng = random.Random(5)
            while proxy.connections < 3 and not fleet.done():  # faults hit live connections
                await asyncio.sleep(0.05)
            for fault in itertools.cycle(["reset", "delay", "half-open"]):
                if fleet.done():
                    break
                if fault == "delay":
                    proxy.delay = rng.uniform(0.02, 0.2)
                    await asyncio.sleep(1.0)
                    proxy.delay = 0.0
                elif fault == "reset":
                    proxy.reset()
                else:
                    proxy.blackhole = True
                    await asyncio.sleep(rng.uniform(1.0, 3.0))
                    proxy.blackhole = False
                done.append(fault)
                await asyncio.sleep(rng.uniform(0.2, 0.8))
            return done

        # Execute
        faults = asyncio.create_task(chaos())
        try:
            finals = await asyncio.wait_for(fleet, 120)
        finally:
            proxy.blackhole = False
            injected = await faults
            await proxy.stop()
    # Assert: every kind of fault happened, the run completed, each update counted once
    assert {"delay", "reset", "half-open"} <= set(injected), injected
    assert finals == [rounds] * 3
    assert proxy.connections > 3  # the robots reconnected after resets and dead links
    _check_exactly_once(tmp_path / "state", initial, rounds, acked)
