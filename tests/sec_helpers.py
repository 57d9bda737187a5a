"""Helpers of the security tests: raw calls a stranger can make, and model checks."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model

from fedrl.codec import iter_chunks, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import meta_to_pb
from fedserver.limits import TransferQueue

Metadata = Sequence[tuple[str, str]] | None


def note_transfer_memory_held(monkeypatch: pytest.MonkeyPatch) -> asyncio.Event:
    """An event set whenever a transfer takes room in a ``TransferQueue`` (an upload holds the
    upload memory): a test waits on it instead of guessing how long a header takes to get in."""
    holding = asyncio.Event()
    hold_within = TransferQueue.hold_within

    @asynccontextmanager
    async def noted(queue: TransferQueue, *args: Any) -> AsyncIterator[None]:
        async with hold_within(queue, *args):
            holding.set()
            yield

    monkeypatch.setattr(TransferQueue, "hold_within", noted)
    return holding


def upload_messages(model: Model, chunk: int = 256, **fields: Any) -> list[pb.UpdateChunk]:
    """The message stream of an upload of ``model`` (header fields overridable)."""
    meta, views = prepare(model)
    fields.setdefault("update_id", "u-raw")
    fields.setdefault("kind", pb.UPDATE_KIND_TRAINED)
    fields.setdefault("base_version", 0)
    fields.setdefault("num_samples", 1)
    header = pb.UpdateHeader(payload=meta_to_pb(meta), **fields)
    return [pb.UpdateChunk(header=header)] + [
        pb.UpdateChunk(data=c) for c in iter_chunks(views, chunk)
    ]


async def call(
    channel: grpc.aio.Channel, method: str, request: Any, metadata: Metadata = None
) -> grpc.StatusCode:
    """One raw RPC; returns its status code (OK if it succeeded)."""
    stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
    try:
        if method in ("UploadUpdate", "Exchange"):

            async def gen() -> AsyncIterator[pb.UpdateChunk]:
                for m in request:
                    yield m

            if method == "UploadUpdate":
                await stub.UploadUpdate(gen(), timeout=10, metadata=metadata)
            else:
                async for _ in stub.Exchange(gen(), timeout=10, metadata=metadata):
                    pass
        elif method == "ExchangeSmall":
            await stub.ExchangeSmall(pb.UpdateChunks(chunks=request), timeout=10, metadata=metadata)
        elif method == "DownloadModel":
            async for _ in stub.DownloadModel(request, timeout=10, metadata=metadata):
                pass
        else:
            await getattr(stub, method)(request, timeout=10, metadata=metadata)
    except grpc.aio.AioRpcError as exc:
        return exc.code()
    return grpc.StatusCode.OK


def every_rpc(model: Model, client_id: str) -> list[tuple[str, Any]]:
    """One request of each RPC, naming ``client_id``."""
    return [
        ("Join", pb.JoinRequest(client_id=client_id)),
        ("DownloadModel", pb.DownloadRequest(client_id=client_id, after_version=-1)),
        ("UploadUpdate", upload_messages(model, client_id=client_id)),
        (
            "Exchange",
            upload_messages(
                model,
                client_id=client_id,
                next=pb.DownloadRequest(client_id=client_id, after_version=0),
            ),
        ),
        (
            "ExchangeSmall",
            upload_messages(
                model,
                client_id=client_id,
                next=pb.DownloadRequest(client_id=client_id, after_version=0),
            ),
        ),
        ("GetStatus", pb.StatusRequest(client_id=client_id)),
        ("Leave", pb.LeaveRequest(client_id=client_id)),
    ]


async def assert_model(srv: Any, version: int, model: Model) -> None:
    """The server's global model is ``version`` with exactly ``model``'s weights, and no
    update is waiting."""
    status = srv.coordinator.status()
    assert status.global_version == version, status
    assert status.pending_updates == 0, status
    for name, array in srv.store.load_model(version).items():
        np.testing.assert_array_equal(array, model[name])
    snapshot = await srv.coordinator.wait_for_version(-1, 0)
    assert snapshot is not None and snapshot.version == version
