"""Crash safety: SIGKILL mid-round, restart, completion; retries; a client dropping mid-upload."""

from __future__ import annotations

import asyncio
import random
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import FAST_RETRY, Model, make_model

from fedclient.client import FederationClient, RetryPolicy
from fedrl.codec import iter_chunks, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import meta_to_pb

pytestmark = pytest.mark.asyncio


def _args(state: Path, *extra: str) -> list[str]:
    return ["--listen", "127.0.0.1:0", "--state-dir", str(state), *extra]


def _plus(model: Model, amount: float) -> Model:
    return {k: v + np.float32(amount) for k, v in model.items()}


@pytest.mark.parametrize("sync", [[], ["--no-sync-updates"]], ids=["fsync", "no-fsync"])
async def test_sigkill_mid_round_then_restart_completes_without_losing_updates(
    server_process: Any, tmp_path: Path, sync: list[str]
) -> None:
    # Prepare: a server, 2 clients, round 1 half reported (without fsync the kernel still
    # holds the acknowledged update's file when the process dies)
    state = tmp_path / "state"
    proc = server_process(_args(state, "--rounds", "2", "--min-clients", "2", *sync))
    proc.start()
    initial = make_model(0)
    a, b = proc.client("a"), proc.client("b")
    await a.join()
    await b.join()
    await proc.publish_initial(initial)
    ack = await a.push(_plus(initial, 1.0), base_version=0, num_samples=10, update_id="a-r1")
    # Execute: kill -9, restart on the same state dir (new port), b reports
    proc.kill()
    proc.start()
    a2, b2 = proc.client("a"), proc.client("b")
    status = await b2.status()
    await b2.push(_plus(initial, 3.0), base_version=0, num_samples=10)
    retry = await a2.push(_plus(initial, 1.0), base_version=0, num_samples=10, update_id="a-r1")
    v1 = await a2.wait_for_model(0, timeout=20)
    # Assert: a's acknowledged update survived the crash and counted exactly once
    assert ack.round == 1 and status.global_version == 0 and status.pending_updates == 1
    assert retry.duplicate
    bias = np.asarray(v1.weights["fc1.bias"], dtype=np.float64)
    np.testing.assert_allclose(bias, initial["fc1.bias"] + 2.0, rtol=1e-5)
    # ...and the run completes
    await asyncio.gather(
        a2.push(_plus(v1.weights, 1.0), base_version=1, num_samples=1),
        b2.push(_plus(v1.weights, 1.0), base_version=1, num_samples=1),
    )
    final = await a2.wait_for_model(1, timeout=20)
    assert final.version == 2 and final.run_complete
    for c in (a, b, a2, b2):
        await c.close()
    assert proc.terminate() == 0


async def _fleet(proc: Any, stop: asyncio.Event, seen: list[int]) -> None:
    """Two clients training round after round until stopped (the server may die anytime)."""

    async def robot(cid: str) -> None:
        client = proc.client(
            cid, retry=RetryPolicy(initial=0.05, max_delay=0.2, max_elapsed=2.0), call_timeout=2
        )
        try:
            await client.join()
            version = -1
            while not stop.is_set():
                model = await client.wait_for_model(version, timeout=5, poll=0.5)
                seen.append(model.version)
                version = model.version
                if model.run_complete:
                    return
                try:
                    await client.push(
                        _plus(model.weights, 0.5), base_version=version, num_samples=1
                    )
                except Exception:
                    return
        except Exception:
            return
        finally:
            await client.close()

    await asyncio.gather(robot("r0"), robot("r1"))


async def test_repeated_sigkill_at_random_moments_never_goes_backwards(
    server_process: Any, tmp_path: Path
) -> None:
    state = tmp_path / "state"
    proc = server_process(
        _args(
            state,
            "--rounds",
            "1000",
            "--min-clients",
            "2",
            "--initial-model",
            str(tmp_path / "init.npz"),
        )
    )
    np.savez(tmp_path / "init.npz", **make_model(1))  # type: ignore[arg-type]
    rng = random.Random(7)
    highest = 0
    for _ in range(4):
        proc.start()
        seen: list[int] = []
        stop = asyncio.Event()
        fleet = asyncio.create_task(_fleet(proc, stop, seen))
        await asyncio.sleep(rng.uniform(0.3, 1.2))
        proc.kill()
        stop.set()
        await asyncio.wait_for(fleet, 30)
        proc.start()
        probe = proc.client("probe")
        status = await probe.status()
        model = await probe.pull(-1)
        await probe.close()
        proc.kill()
        # Every version a client saw is persisted; versions only move forward
        assert model is not None and model.version == status.global_version
        assert status.global_version >= max(seen, default=0) >= highest
        highest = status.global_version
        # A model file exists for the current version and loads cleanly
        assert (state / "models" / f"v{status.global_version:08d}.fedrlt").exists()
    assert highest > 0


async def test_client_retries_until_server_comes_up(server_process: Any, tmp_path: Path) -> None:
    proc = server_process(_args(tmp_path / "state", "--listen", "127.0.0.1:0"))
    proc.start()
    port = proc.port
    proc.kill()  # the port is now free and nothing listens there

    async def late_start() -> None:
        await asyncio.sleep(1.0)
        proc.args = _args(tmp_path / "state", "--listen", f"127.0.0.1:{port}")
        await asyncio.to_thread(proc.start)

    client = FederationClient(
        f"127.0.0.1:{port}",
        "a",
        retry=FAST_RETRY,
        call_timeout=5,
        credentials=proc.credentials("a"),
    )
    starter = asyncio.create_task(late_start())
    info = await client.join()
    await starter
    assert info.global_version == -1
    await client.close()


async def test_client_disconnect_mid_upload_leaves_no_trace(server_factory: Any) -> None:
    async with server_factory(rounds=2, min_clients=2) as srv:
        client = srv.client("a")
        await client.join()
        initial = make_model(2)
        await srv.publish_initial(initial)
        meta, views = prepare(_plus(initial, 1.0))
        chunks = list(iter_chunks(views, 32))
        half_sent = asyncio.Event()

        async def gen() -> AsyncIterator[pb.UpdateChunk]:
            header = pb.UpdateHeader(
                client_id="a",
                update_id="cut",
                kind=pb.UPDATE_KIND_TRAINED,
                base_version=0,
                num_samples=1,
                payload=meta_to_pb(meta),
            )
            yield pb.UpdateChunk(header=header)
            for c in chunks[: len(chunks) // 2]:
                yield pb.UpdateChunk(data=c)
            half_sent.set()
            await asyncio.sleep(60)  # the robot loses its connection here

        channel = srv.channel()
        stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
        call = stub.UploadUpdate(gen(), metadata=srv.metadata("a"))
        await asyncio.wait_for(half_sent.wait(), 10)
        await asyncio.sleep(0.2)
        call.cancel()
        await channel.close()
        await asyncio.sleep(0.2)
        assert srv.coordinator.status().pending_updates == 0
        assert srv.store.find_update("cut") is None
        assert list(srv.store.updates.iterdir()) == []  # the half-written file is gone too
        # the same update, sent whole, is accepted normally afterwards
        result = await client.push(
            _plus(initial, 1.0), base_version=0, num_samples=1, update_id="cut"
        )
        assert not result.duplicate and srv.coordinator.status().pending_updates == 1
        assert [p.name for p in srv.store.updates.iterdir()] == ["cut.fedrlt"]
        stored = srv.store.load_update(srv.store.find_update("cut"))
        for name, array in _plus(initial, 1.0).items():
            np.testing.assert_array_equal(stored[name], array)
        await client.close()


async def test_update_whose_file_was_lost_is_dropped_and_can_be_sent_again(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: an acknowledged update written without fsync, whose file then vanished (what a
    # power cut can do with sync_updates = false)
    initial = make_model(7)
    async with server_factory(rounds=1, min_clients=2, sync_updates=False) as srv:
        a = srv.client("a")
        await a.join()
        await srv.publish_initial(initial)
        await a.push(_plus(initial, 1.0), base_version=0, num_samples=1, update_id="gone")
        await a.close()
        path = srv.store.updates / "gone.fedrlt"
    path.unlink()
    # Execute: restart on the same state dir
    with caplog.at_level("WARNING", logger="fedserver"):
        async with server_factory(rounds=1, min_clients=2, sync_updates=False) as srv:
            status = srv.coordinator.status()
            a = srv.client("a")
            again = await a.push(
                _plus(initial, 1.0), base_version=0, num_samples=1, update_id="gone"
            )
            await a.close()
    # Assert: the server starts without it, says so, and accepts it when it comes again
    assert status.pending_updates == 0 and status.global_version == 0
    assert any(r.getMessage() == "update_lost" for r in caplog.records)
    assert not again.duplicate
