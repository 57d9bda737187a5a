"""Every kind of bad input gets a clear status, and the global model is left untouched."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model

from fedclient.client import (
    DuplicateUpdateError,
    InvalidRequestError,
    OutOfOrderError,
    RejectedError,
    StaleUpdateError,
)
from fedrl.codec import iter_chunks, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import meta_to_pb
from fedserver.auth import CredentialDB

pytestmark = pytest.mark.asyncio


def _header(model: Model, **fields: Any) -> tuple[pb.UpdateHeader, list[bytes]]:
    meta, views = prepare(model)
    fields.setdefault("client_id", "a")
    fields.setdefault("update_id", "u1")
    fields.setdefault("kind", pb.UPDATE_KIND_TRAINED)
    fields.setdefault("base_version", 0)
    fields.setdefault("num_samples", 1)
    header = pb.UpdateHeader(payload=meta_to_pb(meta), **fields)
    return header, list(iter_chunks(views, 64))


async def _raw_upload(
    srv: Any, messages: list[pb.UpdateChunk], as_client: str = "a"
) -> grpc.aio.AioRpcError:
    async def gen() -> AsyncIterator[pb.UpdateChunk]:
        for m in messages:
            yield m

    async with srv.channel() as channel:
        stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await stub.UploadUpdate(gen(), timeout=10, metadata=srv.metadata(as_client))
    return info.value


@pytest.fixture
async def ready(server_factory: Any) -> AsyncIterator[tuple[Any, Any, Model]]:
    """A server at version 0 with client 'a' joined; yields (server, client, global model)."""
    async with server_factory(rounds=3, min_clients=2, max_upload_bytes=1 << 16) as srv:
        client = srv.client("a")
        await client.join()
        initial = make_model(0)
        await srv.publish_initial(initial)
        yield srv, client, initial
        await client.close()


async def _assert_untouched(srv: Any, initial: Model) -> None:
    status = srv.coordinator.status()
    assert status.global_version == 0 and status.pending_updates == 0
    snapshot = await srv.coordinator.wait_for_version(-1, 0)
    assert snapshot is not None and snapshot.version == 0
    for name, array in srv.coordinator.store.load_model(0).items():
        np.testing.assert_array_equal(array, initial[name])
    # nor is anything of the refused upload left in the state dir (not even a temp file)
    assert sorted(p.name for p in srv.coordinator.store.updates.iterdir()) == []


def _renamed(m: Model) -> Model:
    return {("fc9.weight" if k == "fc1.weight" else k): v for k, v in m.items()}


def _reshaped(m: Model) -> Model:
    return {**m, "fc1.bias": np.zeros(9, np.float32)}


def _retyped(m: Model) -> Model:
    return {**m, "fc1.bias": m["fc1.bias"].astype(np.float64)}


def _with(value: float) -> Callable[[Model], Model]:
    def f(m: Model) -> Model:
        bad = m["fc2.weight"].copy()
        bad[1, 2] = value
        return {**m, "fc2.weight": bad}

    return f


@pytest.mark.parametrize(
    ("corrupt", "error", "message"),
    [
        (_renamed, InvalidRequestError, r"missing \['fc1.weight'\], unexpected \['fc9.weight'\]"),
        (_reshaped, InvalidRequestError, r"'fc1.bias': expected dtype <f4 shape \[8\]"),
        (
            _retyped,
            InvalidRequestError,
            r"'fc1.bias': expected dtype <f4 shape \[8\], got dtype <f8",
        ),
        (_with(float("nan")), InvalidRequestError, "'fc2.weight' contains NaN or Inf"),
        (_with(float("inf")), InvalidRequestError, "'fc2.weight' contains NaN or Inf"),
    ],
)
async def test_malformed_models_are_rejected(
    ready: tuple[Any, Any, Model], corrupt: Callable[[Model], Model], error: type, message: str
) -> None:
    srv, client, initial = ready
    with pytest.raises(error, match=message) as info:
        await client.push(corrupt(initial), base_version=0, num_samples=1)
    assert isinstance(info.value, RejectedError)
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT
    await _assert_untouched(srv, initial)


async def test_truncated_upload_is_data_loss(ready: tuple[Any, Any, Model]) -> None:
    srv, _, initial = ready
    header, chunks = _header(initial)
    msgs = [pb.UpdateChunk(header=header)] + [pb.UpdateChunk(data=c) for c in chunks[:-1]]
    err = await _raw_upload(srv, msgs)
    assert err.code() == grpc.StatusCode.DATA_LOSS
    assert "transfer truncated" in (err.details() or "")
    await _assert_untouched(srv, initial)


async def test_corrupted_chunk_fails_checksum(ready: tuple[Any, Any, Model]) -> None:
    srv, _, initial = ready
    header, chunks = _header(initial)
    chunks[1] = bytes([chunks[1][0] ^ 1]) + chunks[1][1:]
    msgs = [pb.UpdateChunk(header=header)] + [pb.UpdateChunk(data=c) for c in chunks]
    err = await _raw_upload(srv, msgs)
    assert err.code() == grpc.StatusCode.DATA_LOSS
    assert "checksum mismatch" in (err.details() or "")
    await _assert_untouched(srv, initial)


async def test_data_before_header_and_empty_stream(ready: tuple[Any, Any, Model]) -> None:
    srv, _, initial = ready
    err = await _raw_upload(srv, [pb.UpdateChunk(data=b"1234")])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "must start with an UpdateHeader" in (err.details() or "")
    err = await _raw_upload(srv, [])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    await _assert_untouched(srv, initial)


async def test_oversized_upload_is_resource_exhausted(ready: tuple[Any, Any, Model]) -> None:
    srv, client, initial = ready
    big = {**initial, "fc1.weight": np.zeros((256, 256), np.float32)}  # 256 KiB > 64 KiB limit
    with pytest.raises(InvalidRequestError, match="exceeds this server's limit of 65536") as info:
        await client.push(big, base_version=0, num_samples=1)
    assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    await _assert_untouched(srv, initial)


async def test_unknown_client_is_not_found(ready: tuple[Any, Any, Model]) -> None:
    srv, _, initial = ready
    # "stranger" holds a valid credential but never joined
    header, chunks = _header(initial, client_id="stranger")
    err = await _raw_upload(
        srv,
        [pb.UpdateChunk(header=header)] + [pb.UpdateChunk(data=c) for c in chunks],
        as_client="stranger",
    )
    assert err.code() == grpc.StatusCode.NOT_FOUND
    assert "call Join first" in (err.details() or "")
    await _assert_untouched(srv, initial)


async def test_leave_of_unknown_client_is_not_found(ready: tuple[Any, Any, Model]) -> None:
    srv, _, _ = ready
    async with srv.channel() as channel:
        with pytest.raises(grpc.aio.AioRpcError) as info:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            await stub.Leave(pb.LeaveRequest(client_id="ghost"), metadata=srv.metadata("ghost"))
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


async def test_second_update_for_the_same_round(ready: tuple[Any, Any, Model]) -> None:
    srv, client, initial = ready
    first = await client.push(initial, base_version=0, num_samples=1, update_id="first")
    with pytest.raises(DuplicateUpdateError, match="already submitted an update for round 1"):
        await client.push(initial, base_version=0, num_samples=1, update_id="second")
    again = await client.push(initial, base_version=0, num_samples=1, update_id="first")
    assert not first.duplicate and again.duplicate
    assert srv.coordinator.status().pending_updates == 1


async def test_stale_and_future_base_versions(ready: tuple[Any, Any, Model]) -> None:
    srv, client, initial = ready
    with pytest.raises(OutOfOrderError, match="base version 5 is newer than the global model"):
        await client.push(initial, base_version=5, num_samples=1)
    # Close round 1 (client b reports too), then a's update built on version 0 is stale.
    b = srv.client("b")
    await b.join()
    await asyncio.gather(
        client.push(initial, base_version=0, num_samples=1),
        b.push(initial, base_version=0, num_samples=1),
    )
    await client.wait_for_model(0, timeout=10)
    with pytest.raises(StaleUpdateError, match="built on version 0") as info:
        await client.push(initial, base_version=0, num_samples=1)
    assert info.value.code == grpc.StatusCode.FAILED_PRECONDITION
    await b.close()


async def test_calls_out_of_order(server_factory: Any) -> None:
    async with server_factory() as srv:
        client, operator = srv.client("a"), srv.operator()
        await client.join()
        with pytest.raises(OutOfOrderError, match="no global model exists yet"):
            await client.push(make_model(0), base_version=0, num_samples=1)
        await operator.push(make_model(0), base_version=-1, num_samples=0, initial=True)
        with pytest.raises(OutOfOrderError, match="a global model already exists"):
            await operator.push(make_model(1), base_version=-1, num_samples=0, initial=True)
        await client.close()
        await operator.close()


async def test_bad_client_id_is_invalid(server_factory: Any, tmp_path: Any) -> None:
    # no credential can be issued for it...
    with pytest.raises(ValueError, match=r"identity '\.\./\.\./etc' is invalid"):
        CredentialDB(tmp_path / "creds").add("../../etc")
    # ...and a server that takes ids as claimed (auth = none) refuses it as well
    async with server_factory(auth="none") as srv:
        client = srv.client("../../etc")
        with pytest.raises(InvalidRequestError, match=r"client_id '\.\./\.\./etc' is invalid"):
            await client.join()
        await client.close()


async def test_unknown_client_push_via_library_rejoins(ready: tuple[Any, Any, Model]) -> None:
    srv, _, initial = ready
    newcomer = srv.client("newcomer")  # never called join(): the library joins on NOT_FOUND
    result = await newcomer.push(initial, base_version=0, num_samples=1)
    assert result.round == 1 and srv.coordinator.status().pending_updates == 1
    await newcomer.close()
