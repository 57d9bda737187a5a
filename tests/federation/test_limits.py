"""Limits that keep a dead, slow or hoarding client from holding the server: client expiry,
accepted updates spilled to disk past the memory budget, connection idle and age limits,
concurrent calls per identity; and the operator's management calls."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import grpc
import numpy as np
import pytest
from faultproxy import FaultProxy
from fed_helpers import Model, make_model
from sec_helpers import note_transfer_memory_held, upload_messages

from fedclient.client import FederationClient, PermissionDeniedError
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedserver.config import Limits
from fedserver.limits import TransferQueue


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


async def test_a_silent_robot_expires_and_stops_holding_the_round(server_factory: Any) -> None:
    # Prepare: two robots; the round would wait 600 s for both, but "gone" goes silent
    model = make_model(0)
    limits = Limits(client_timeout=1.0)
    async with server_factory(rounds=2, min_clients=1, round_deadline=600, limits=limits) as srv:
        await srv.publish_initial(model)
        alive, gone = srv.client("alive"), srv.client("gone")
        await alive.join()
        await gone.join()
        await gone.close()  # (it crashed)
        started = time.monotonic()
        await alive.push(_plus(model, 1.0), base_version=0, num_samples=1)
        v1 = await alive.wait_for_model(0, timeout=10, poll=0.3)  # its calls keep it seen
        waited = time.monotonic() - started
        status = srv.coordinator.status("gone")
        rows = {c.client_id: c for c in srv.store.clients()}
        # it comes back: its next call finds it unknown, and the library joins again
        back = srv.client("gone")
        result = await back.push(_plus(v1.weights, 1.0), base_version=1, num_samples=1)
        await back.close()
        await alive.close()
    # Assert: the round closed after ~the timeout, not the deadline; the registry says why
    assert v1.version == 1 and waited < 5
    assert not status.registered
    assert not rows["gone"].active and rows["alive"].active
    assert result.message == "accepted"


async def test_last_seen_is_kept_up_to_date(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    import fedserver.coordinator as coordinator

    monkeypatch.setattr(coordinator, "_SEEN_FLUSH", 0.2)
    async with server_factory() as srv:
        robot = srv.client("r")
        await robot.join()
        joined = {c.client_id: c.last_seen for c in srv.store.clients()}["r"]
        await asyncio.sleep(0.5)
        await robot.status()
        await asyncio.sleep(1.5)  # the deadline loop writes last_seen out
        seen = {c.client_id: c.last_seen for c in srv.store.clients()}["r"]
        await robot.close()
    assert seen >= joined + 0.4


@pytest.mark.parametrize(
    ("aggregator", "held_expected", "result"),
    [("median", [True, False], 2.0), ("mean", [False, False], 3.0)],
    ids=["batch-rule", "streamed-mean"],
)
async def test_accepted_updates_past_the_memory_budget_wait_on_disk(
    server_factory: Any, aggregator: str, held_expected: list[bool], result: float
) -> None:
    # Prepare: a 256 KiB model and room for one update in memory; three robots report
    # (the mean is folded into a running sum as updates arrive: it holds none of them)
    model = {"w": np.zeros(1 << 16, np.float32), "b": np.zeros(4, np.float32)}
    limits = Limits(pending_memory_mb=0.3)
    async with server_factory(
        rounds=1,
        min_clients=3,
        limits=limits,
        norm_bound=0,
        strategy_params={"aggregator": aggregator},
    ) as srv:
        await srv.publish_initial(model)
        robots = [srv.client(f"r{i}") for i in range(3)]
        for r in robots:
            await r.join()
        for i, r in enumerate(robots[:2]):
            await r.push(_plus(model, float(i + 1)), base_version=0, num_samples=1)
        held = [p.weights is not None for p in srv.coordinator._pending]
        in_memory = srv.coordinator._pending_bytes
        await robots[2].push(_plus(model, 6.0), base_version=0, num_samples=1)
        v1 = await robots[0].wait_for_model(0, timeout=10)
        for r in robots:
            await r.close()
    # Assert: with the batch rule one update held in memory, the other read back from its
    # file; the streamed mean holds none; both exact
    assert held == held_expected
    assert in_memory == sum(a.nbytes for a in model.values()) * held_expected.count(True)
    np.testing.assert_allclose(v1.weights["w"], result)


async def test_idle_and_old_connections_are_recycled(server_factory: Any) -> None:
    limits = Limits(connection_idle=0.5, connection_age=1.5, connection_age_grace=0.5)
    async with server_factory(limits=limits) as srv:
        proxy = FaultProxy(srv.server.port)
        await proxy.start()
        client = FederationClient(
            f"127.0.0.1:{proxy.port}", "r", credentials=srv.credentials("r"), call_timeout=5
        )
        try:
            await client.join()
            await asyncio.sleep(1.2)  # idle: the server closes the connection
            await client.status()
            after_idle = proxy.connections
            for _ in range(20):  # busy for 2 s: the connection still ages out
                await client.status()
                await asyncio.sleep(0.1)
            after_age = proxy.connections
        finally:
            await client.close()
            await proxy.stop()
    assert after_idle == 2  # a new connection, transparently
    assert after_age >= 3


async def test_one_identity_cannot_hold_more_than_its_calls(server_factory: Any) -> None:
    async with server_factory(limits=Limits(calls_per_identity=3), max_wait=5.0) as srv:
        await srv.publish_initial(make_model(1))
        async with srv.channel() as channel:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            md = srv.metadata("hog")
            polls = [
                stub.DownloadModel(pb.DownloadRequest(after_version=0, wait_seconds=5), metadata=md)
                for _ in range(6)
            ]

            async def drain(call: Any) -> grpc.StatusCode:
                try:
                    async for _ in call:
                        pass
                except grpc.aio.AioRpcError as exc:
                    return exc.code()
                except asyncio.CancelledError:
                    return grpc.StatusCode.CANCELLED
                return grpc.StatusCode.OK

            waiting = [asyncio.create_task(drain(c)) for c in polls]
            await asyncio.sleep(0.5)
            # another robot is not affected
            async with srv.client("other") as other:
                info = await other.join()
            for c in polls:
                c.cancel()
            codes = await asyncio.gather(*waiting)
    assert codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) == 3
    assert info.global_version == 0


async def test_the_operator_removes_a_robot_and_reads_any_status(server_factory: Any) -> None:
    model = make_model(2)
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        await a.push(_plus(model, 1.0), base_version=0, num_samples=1)
        async with srv.operator() as op:
            seen = await op._transport.status("b", 5.0)
            await op._transport.leave("b", "maintenance", 5.0)  # the round stops waiting for b
            with pytest.raises(PermissionDeniedError, match="operators do not train"):
                await op.join()
        v1 = await a.wait_for_model(0, timeout=10)
        for c in (a, b):
            await c.close()
    assert seen.registered and not seen.reported_this_round
    assert v1.version == 1


async def test_transfers_have_deadlines(server_factory: Any) -> None:
    # a long-poll past download_timeout is cut; so is an upload that trickles past
    # upload_timeout (each chunk within the idle timeout)
    model = make_model(3)
    limits = Limits(download_timeout=0.5, upload_timeout=1.0, stream_idle_timeout=30.0)
    async with server_factory(limits=limits, max_wait=10.0) as srv:
        await srv.publish_initial(model)
        async with srv.client("t") as robot:
            await robot.join()
        async with srv.channel() as channel:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            started = time.monotonic()
            poll = stub.DownloadModel(
                pb.DownloadRequest(after_version=0, wait_seconds=10), metadata=srv.metadata("t")
            )
            with pytest.raises(grpc.aio.AioRpcError) as download:
                async for _ in poll:
                    pass
            download_took = time.monotonic() - started
            messages = upload_messages(_plus(model, 1.0), chunk=16, client_id="t")

            async def trickle() -> Any:
                for m in messages:
                    yield m
                    await asyncio.sleep(0.2)

            started = time.monotonic()
            with pytest.raises(grpc.aio.AioRpcError) as upload:
                await stub.UploadUpdate(trickle(), metadata=srv.metadata("t"))
            upload_took = time.monotonic() - started
        leftovers = list(srv.store.updates.iterdir())
    assert download.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "download_timeout" in (download.value.details() or "") and download_took < 3
    assert upload.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "upload_timeout" in (upload.value.details() or "") and upload_took < 3
    assert leftovers == []


async def test_oversized_metadata_is_refused(server_factory: Any) -> None:
    limits = Limits(max_metadata_bytes=4096)
    async with server_factory(limits=limits) as srv, srv.channel() as channel:
        stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
        junk = (*srv.metadata("m"), ("x-junk", "a" * 8000))
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await stub.GetStatus(pb.StatusRequest(), metadata=junk, timeout=5)
        ok = await stub.GetStatus(pb.StatusRequest(), metadata=srv.metadata("m"), timeout=5)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert ok.global_version == -1


@pytest.mark.asyncio
async def test_downloads_past_the_send_budget_wait_their_turn_in_order() -> None:
    # Prepare: room for two 4-byte downloads; a fifth larger than the whole budget
    queue = TransferQueue(8)
    order: list[str] = []
    gate = asyncio.Event()

    async def download(name: str, nbytes: int) -> None:
        async with queue.hold(nbytes):
            order.append(name)
            await gate.wait()

    # Execute: four downloads start, two get in; one waiter is cancelled; then all finish
    tasks = {n: asyncio.create_task(download(n, 4)) for n in "abcd"}
    await asyncio.sleep(0.01)
    in_flight = (list(order), queue.used)
    tasks["c"].cancel()
    big = asyncio.create_task(download("big", 100))
    await asyncio.sleep(0.01)
    gate.set()
    await asyncio.gather(*(t for n, t in tasks.items() if n != "c"), big)
    # Assert: at most the budget at once, first come first served, the cancelled one
    # skipped, the oversized one served alone; nothing left held
    assert in_flight == (["a", "b"], 8)
    assert order == ["a", "b", "d", "big"] and tasks["c"].cancelled()
    assert queue.used == 0


@pytest.mark.parametrize("wait", [10.0, 0.3])
async def test_an_upload_past_the_upload_memory_waits_its_turn_then_is_refused(
    server_factory: Any, wait: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: room for one 1 MiB upload; "first" sends half of its update and holds it
    model = {"w": np.zeros(1 << 18, np.float32)}
    limits = Limits(upload_memory_mb=1.5, upload_queue_wait=wait)
    holding = note_transfer_memory_held(monkeypatch)  # set once an upload holds the memory
    async with server_factory(rounds=2, min_clients=2, limits=limits) as srv:
        await srv.publish_initial(model)
        for name in ("first", "second"):
            async with srv.client(name) as robot:
                await robot.join()
        async with srv.channel() as channel:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            release = asyncio.Event()

            async def held(name: str) -> Any:
                messages = upload_messages(_plus(model, 1.0), chunk=1 << 16, client_id=name,
                                           update_id=f"u-{name}")  # fmt: skip
                for i, m in enumerate(messages):
                    if name == "first" and i == len(messages) // 2:
                        await release.wait()
                    yield m

            async def upload(name: str) -> Any:
                return await stub.UploadUpdate(held(name), metadata=srv.metadata(name), timeout=30)

            holding.clear()  # (the initial model's upload held it too)
            first = asyncio.create_task(upload("first"))
            # (a fixed 0.3 s was not always enough under load for its header to get in)
            await asyncio.wait_for(holding.wait(), 30)
            # Execute: a second upload arrives while the memory is taken
            started = time.monotonic()
            second = asyncio.create_task(upload("second"))
            if wait < 1:  # refused while the first still holds it (bounded)
                await asyncio.wait({second}, timeout=wait + 10)
            else:
                await asyncio.sleep(0.5)
            waiting = not second.done()
            release.set()
            first_result = await first
            try:
                second_result: Any = await second
            except grpc.aio.AioRpcError as exc:
                second_result = exc
            took = time.monotonic() - started
    # Assert: the second upload waited rather than being refused at once; within the wait
    # it got in when the first was done, past the wait it was refused (retry later)
    assert first_result.message == "accepted", first_result
    if wait > 1:
        assert waiting, "the second upload was answered before the memory was free"
        assert not isinstance(second_result, grpc.aio.AioRpcError), second_result
        assert second_result.message == "accepted"
    else:
        assert not waiting
        assert isinstance(second_result, grpc.aio.AioRpcError)
        assert second_result.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert f"stayed full for {wait:g} s" in (second_result.details() or "")
        assert wait <= took < wait + 5
