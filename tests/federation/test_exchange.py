"""Exchange and ExchangeSmall (UploadUpdate then DownloadModel in one call) over real gRPC on
127.0.0.1. Each test runs twice: with the model in one message each way (ExchangeSmall, what a
robot uses for a small model) and streamed (Exchange, what it uses for a large one)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model
from live_server import CountingInterceptor, LiveServer, second_face
from sec_helpers import upload_messages

from fedclient.client import (
    FederationClient,
    GlobalModel,
    InvalidRequestError,
    LeftOut,
    PermissionDeniedError,
    StaleUpdateError,
)
from fedrl.codec import prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import SMALL_EXCHANGE_BYTES
from fedserver.coordinator import UpdateHeader

pytestmark = pytest.mark.asyncio


@pytest.fixture(params=["ExchangeSmall", "Exchange"])
def rpc(request: Any, monkeypatch: pytest.MonkeyPatch) -> str:
    """The call the robots of a test that asks for it make (``srv.client`` robots, and those
    built with :func:`_small`): the test runs once with each."""
    if request.param == "Exchange":
        original = LiveServer.client

        def streaming(self: LiveServer, client_id: str, **kwargs: Any) -> FederationClient:
            return original(self, client_id, **{"small_exchange_bytes": 0, **kwargs})

        monkeypatch.setattr(LiveServer, "client", streaming)
    return str(request.param)


def _small(rpc: str) -> int:
    return SMALL_EXCHANGE_BYTES if rpc == "ExchangeSmall" else 0


def _shifted(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


async def test_the_upload_brings_back_the_version_its_round_made(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(0)
    async with server_factory(rounds=3, min_clients=2) as srv:
        a, b = srv.client("robot-a"), srv.client("robot-b")
        for c in (a, b):
            await c.join()
        await srv.publish_initial(initial)
        # a uploads first: its call holds until b's update closes the round
        waiting = asyncio.create_task(
            a.push_and_pull(_shifted(initial, 1.0), base_version=0, num_samples=1, wait=10)
        )
        await asyncio.sleep(0.3)
        assert not waiting.done()
        pushed_b = await b.push(_shifted(initial, 3.0), base_version=0, num_samples=1)
        result, model = await asyncio.wait_for(waiting, 10)
        pulled_b = await b.pull(0)
        for c in (a, b):
            await c.close()
    assert not result.duplicate and result.round == 1 and pushed_b.round == 1
    assert isinstance(model, GlobalModel) and model.version == 1
    assert pulled_b is not None
    for name, w in initial.items():
        got = np.asarray(model.weights[name], dtype=np.float64)
        np.testing.assert_allclose(got, np.asarray(w, dtype=np.float64) + 2.0, rtol=1e-6)
        np.testing.assert_array_equal(model.weights[name], pulled_b.weights[name])


async def test_a_resent_exchange_counts_once_and_still_brings_the_model(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(1)
    async with server_factory(rounds=3, min_clients=1) as srv:
        robot = srv.client("robot-a")
        await robot.join()
        await srv.publish_initial(initial)
        trained = _shifted(initial, 1.0)
        first = await robot.push_and_pull(
            trained, base_version=0, num_samples=5, update_id="u-1", wait=5
        )
        again = await robot.push_and_pull(
            trained, base_version=0, num_samples=5, update_id="u-1", wait=5
        )
        status = srv.coordinator.status()
        await robot.close()
    assert not first[0].duplicate and again[0].duplicate
    assert isinstance(first[1], GlobalModel) and isinstance(again[1], GlobalModel)
    assert first[1].version == again[1].version == 1
    assert status.global_version == 1 and status.pending_updates == 0  # not counted twice


async def test_no_newer_version_in_time_gives_the_acknowledgement_alone(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(2)
    async with server_factory(rounds=3, min_clients=2) as srv:
        robot = srv.client("robot-a")
        await robot.join()
        await srv.publish_initial(initial)
        result, model = await robot.push_and_pull(
            _shifted(initial, 1.0), base_version=0, num_samples=1, wait=0.3
        )
        status = srv.coordinator.status()
        await robot.close()
    assert model is None and not result.duplicate
    assert status.pending_updates == 1  # the update stands


async def test_a_failed_download_half_leaves_the_update_accepted(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(3)
    size = sum(a.nbytes for a in initial.values())
    async with server_factory(rounds=3, min_clients=1) as srv:
        await srv.publish_initial(initial)
        robot = srv.client("robot-a", max_model_bytes=size - 1)  # refuses the next model
        await robot.join()
        result, model = await robot.push_and_pull(
            _shifted(initial, 1.0), base_version=0, num_samples=1, wait=5
        )
        status = srv.coordinator.status()
        await robot.close()
    assert model is None and result.round == 1
    assert status.global_version == 1  # the update made the version


async def test_a_refused_update_raises_before_anything_is_acknowledged(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(4)
    async with server_factory(rounds=3, min_clients=1) as srv:
        robot = srv.client("robot-a")
        await robot.join()
        await srv.publish_initial(initial)
        await robot.push(_shifted(initial, 1.0), base_version=0, num_samples=1)  # version 1
        with pytest.raises(StaleUpdateError):
            await robot.push_and_pull(_shifted(initial, 2.0), base_version=0, num_samples=1, wait=5)
        nan = _shifted(initial, 1.0)
        next(iter(nan.values()))[0] = np.nan
        with pytest.raises(InvalidRequestError):
            await robot.push_and_pull(nan, base_version=1, num_samples=1, wait=5)
        status = srv.coordinator.status()
        await robot.close()
    assert status.global_version == 1 and status.pending_updates == 0


async def test_left_out_robots_learn_of_the_version_without_its_weights(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(5)
    ids = [f"robot-{i}" for i in range(4)]
    async with server_factory(rounds=4, min_clients=2, sample=2, sample_seed=3) as srv:
        robots = {cid: srv.client(cid) for cid in ids}
        for r in robots.values():
            await r.join()
        await srv.publish_initial(initial)
        cohort = [cid for cid in ids if not srv.coordinator.left_out(cid, 0)]
        answers = await asyncio.gather(
            *(
                robots[cid].push_and_pull(
                    _shifted(initial, 1.0),
                    base_version=0,
                    num_samples=1,
                    wait=10,
                    only_if_selected=True,
                )
                for cid in cohort
            )
        )
        selected_next = {cid for cid in ids if not srv.coordinator.left_out(cid, 1)}
        for r in robots.values():
            await r.close()
    assert len(cohort) == 2 and 0 < len(set(cohort) & selected_next) < 2  # (the seed's draw)
    for cid, (_, model) in zip(cohort, answers, strict=True):
        if cid in selected_next:
            assert isinstance(model, GlobalModel) and model.version == 1
        else:
            assert model == LeftOut(1)


async def test_exchange_refuses_a_call_without_next_or_naming_another_robot(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(6)

    async def exchange(stub: Any, messages: list[pb.UpdateChunk], md: Any) -> grpc.StatusCode:
        async def gen() -> AsyncIterator[pb.UpdateChunk]:
            for m in messages:
                yield m

        try:
            if rpc == "ExchangeSmall":
                await stub.ExchangeSmall(pb.UpdateChunks(chunks=messages), timeout=10, metadata=md)
            else:
                async for _ in stub.Exchange(gen(), timeout=10, metadata=md):
                    pass
        except grpc.aio.AioRpcError as exc:
            return exc.code()
        return grpc.StatusCode.OK

    async with server_factory(rounds=3, min_clients=2) as srv:
        await srv.publish_initial(initial)
        async with srv.channel() as channel:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            md = srv.metadata("robot-a")
            await stub.Join(pb.JoinRequest(client_id="robot-a"), metadata=md)
            alone = await exchange(stub, upload_messages(initial, client_id="robot-a"), md)
            other = await exchange(
                stub,
                upload_messages(
                    initial,
                    client_id="robot-a",
                    next=pb.DownloadRequest(client_id="robot-b", after_version=0),
                ),
                md,
            )
            good = await exchange(
                stub,
                upload_messages(
                    initial,
                    client_id="robot-a",
                    next=pb.DownloadRequest(client_id="robot-a", after_version=0),
                ),
                md,
            )
        status = srv.coordinator.status()
    assert alone == grpc.StatusCode.INVALID_ARGUMENT
    assert other == grpc.StatusCode.PERMISSION_DENIED
    assert good == grpc.StatusCode.OK
    assert status.pending_updates == 1  # only the good one was taken in


async def test_against_a_server_without_exchange_it_uploads_alone(
    server_factory: Any, rpc: str
) -> None:
    initial = make_model(7)
    async with server_factory(rounds=3, min_clients=1) as srv:
        await srv.publish_initial(initial)
        old = CountingInterceptor(without=("Exchange", "ExchangeSmall"))
        async with second_face(srv, old) as target:
            robot = FederationClient(
                target,
                "robot-a",
                credentials=srv.credentials("robot-a"),
                small_exchange_bytes=_small(rpc),
            )
            await robot.join()
            first = await robot.push_and_pull(
                _shifted(initial, 1.0), base_version=0, num_samples=1, wait=5
            )
            second = await robot.push_and_pull(
                _shifted(initial, 1.0), base_version=1, num_samples=1, wait=5
            )
            await robot.close()
        status = srv.coordinator.status()
    assert first[1] is None and second[1] is None
    assert not first[0].duplicate and not second[0].duplicate
    assert status.global_version == 2  # both updates made their versions
    # tried until the server said it has no such method (a first try may end INTERNAL:
    # grpc/grpc#36066, retried), then uploads apart
    later = old.order[old.order.index("UploadUpdate") :]
    assert "Exchange" not in later and "ExchangeSmall" not in later, old.order
    assert old.calls["UploadUpdate"] == 2
    assert old.calls["ExchangeSmall"] == (1 if rpc == "ExchangeSmall" else 0), old.order


async def test_against_a_server_without_exchange_small_it_streams(server_factory: Any) -> None:
    initial = make_model(9)
    async with server_factory(rounds=3, min_clients=1) as srv:
        await srv.publish_initial(initial)
        old = CountingInterceptor(without="ExchangeSmall")
        async with second_face(srv, old) as target:
            robot = FederationClient(target, "robot-a", credentials=srv.credentials("robot-a"))
            await robot.join()
            answers = [
                await robot.push_and_pull(
                    _shifted(initial, 1.0), base_version=v, num_samples=1, wait=5
                )
                for v in (0, 1)
            ]
            await robot.close()
    # asked once, told UNIMPLEMENTED, then streamed both updates, each bringing its version
    assert old.order.count("ExchangeSmall") == 1 and old.order.index("ExchangeSmall") == 1
    assert old.calls["Exchange"] == 2 and old.calls["UploadUpdate"] == 0, old.order
    assert [m.version for _, m in answers if isinstance(m, GlobalModel)] == [1, 2]


async def test_a_version_too_large_for_one_message_is_left_to_a_download(
    server_factory: Any,
) -> None:
    # a model of 1.5 MiB, sent by a robot that puts up to 2 MiB in one message
    initial = {"w": np.zeros(3 << 17, dtype=np.float32)}
    assert SMALL_EXCHANGE_BYTES < initial["w"].nbytes <= 2 * SMALL_EXCHANGE_BYTES
    async with server_factory(rounds=3, min_clients=1) as srv:
        await srv.publish_initial(initial)
        counting = CountingInterceptor()
        async with second_face(srv, counting) as target:
            robot = FederationClient(
                target,
                "robot-a",
                credentials=srv.credentials("robot-a"),
                small_exchange_bytes=2 * SMALL_EXCHANGE_BYTES,
            )
            await robot.join()
            result, model = await robot.push_and_pull(
                _shifted(initial, 1.0), base_version=0, num_samples=1, wait=5
            )
            pulled = await robot.pull(0)
            await robot.close()
    # the update went up in one message and made version 1; its weights came by DownloadModel
    assert counting.calls["ExchangeSmall"] == 1 and counting.calls["Exchange"] == 0
    assert result.round == 1 and not result.duplicate and model is None
    assert pulled is not None and pulled.version == 1
    np.testing.assert_allclose(np.asarray(pulled.weights["w"], dtype=np.float32), 1.0)


async def test_impersonating_through_exchange_is_refused(server_factory: Any, rpc: str) -> None:
    initial = make_model(8)
    async with server_factory(rounds=3, min_clients=2) as srv:
        await srv.publish_initial(initial)
        # robot-a's credential, robot-b's name
        robot = FederationClient(
            srv.target,
            "robot-b",
            credentials=srv.credentials("robot-a"),
            small_exchange_bytes=_small(rpc),
        )
        with pytest.raises(PermissionDeniedError):
            await robot.push_and_pull(initial, base_version=0, num_samples=1, wait=1)
        await robot.close()
        status = srv.coordinator.status()
    assert status.pending_updates == 0


async def test_an_update_saved_between_its_two_checks_is_answered_as_a_duplicate(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: two calls carrying one update; both pass the early check before either is in
    initial = make_model(10)
    async with server_factory(rounds=3, min_clients=2) as srv:
        robot = srv.client("robot-a")
        await robot.join()
        await srv.publish_initial(initial)
        coord = srv.coordinator
        trained = _shifted(initial, 1.0)
        meta, _ = prepare(trained)
        header = UpdateHeader(
            client_id="robot-a",
            update_id="u-twice",
            kind="trained",
            base_version=0,
            num_samples=1,
            metrics={},
            meta=meta,
        )
        lookups: list[str] = []
        find = coord.store.find_update

        def counted(update_id: str) -> Any:
            lookups.append(update_id)
            return find(update_id)

        monkeypatch.setattr(coord.store, "find_update", counted)
        first_seen, second_seen = coord.updates_saved, coord.updates_saved
        assert coord.check_header(header) is None and coord.check_header(header) is None
        lookups.clear()
        # Execute
        first = await coord.submit(header, dict(trained), checked_at=first_seen)
        after_first = list(lookups)
        second = await coord.submit(header, dict(trained), checked_at=second_seen)
        status = coord.status()
        await robot.close()
    # Assert: the first skipped the second lookup (nothing was saved since its check), the
    # second looked again and found the first
    assert after_first == [] and lookups == ["u-twice"]
    assert not first.duplicate and second.duplicate
    assert status.pending_updates == 1
