"""The server's per-stream receive window (``Limits.upload_window_mb``) bounds what gRPC
buffers of an upload the server has not read yet."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
from sec_helpers import note_transfer_memory_held, upload_messages

from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedserver.config import Limits, ServerConfig
from fedserver.transport import server_options

_MIB = 1 << 20
_CHUNK = 64 << 10


@pytest.mark.parametrize(("window_mb", "at_most"), [(1.0, 2.0), (4.0, 7.0)])
async def test_a_waiting_upload_sends_no_more_than_the_window_ahead(
    server_factory: Any, window_mb: float, at_most: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: upload memory for one 16 MiB update; "first" takes it and holds it, so that
    # "second" waits in the queue and the server reads none of its data
    model = {"w": np.zeros(4 << 20, np.float32)}
    limits = Limits(upload_memory_mb=20, upload_queue_wait=30, upload_window_mb=window_mb)
    holding = note_transfer_memory_held(monkeypatch)  # set once an upload holds the memory
    async with server_factory(rounds=2, min_clients=2, limits=limits) as srv:
        await srv.publish_initial(model)
        for name in ("first", "second"):
            async with srv.client(name) as robot:
                await robot.join()
        release = asyncio.Event()
        taken = [0]  # data bytes of "second" that gRPC has taken from the generator

        async def first_messages() -> AsyncIterator[Any]:
            messages = upload_messages(model, chunk=_CHUNK, client_id="first", update_id="u-1")
            for i, m in enumerate(messages):
                if i == 2:
                    await release.wait()
                yield m

        async def second_messages() -> AsyncIterator[Any]:
            for m in upload_messages(model, chunk=_CHUNK, client_id="second", update_id="u-2"):
                yield m
                taken[0] += len(m.data)

        async with srv.channel() as one, srv.channel() as other:
            holding.clear()
            first = asyncio.ensure_future(
                pb_grpc.FederationStub(one).UploadUpdate(  # type: ignore[no-untyped-call]
                    first_messages(), metadata=srv.metadata("first"), timeout=60
                )
            )
            await asyncio.wait_for(holding.wait(), 30)
            second = asyncio.ensure_future(
                pb_grpc.FederationStub(other).UploadUpdate(  # type: ignore[no-untyped-call]
                    second_messages(), metadata=srv.metadata("second"), timeout=60
                )
            )
            # Execute: let "second" send what flow control allows, until it stops moving
            deadline = time.monotonic() + 20
            last, still_since = -1, time.monotonic()
            while time.monotonic() < deadline:
                await asyncio.sleep(0.1)
                if taken[0] != last:
                    last, still_since = taken[0], time.monotonic()
                elif time.monotonic() - still_since > 1.0:
                    break
            ahead = taken[0]
            release.set()
            results = await asyncio.gather(first, second)
    # Assert: "second" got about the window ahead (and a little the client buffers), not
    # its whole update (gRPC's BDP probe let it send ~6 MiB here); both then went through
    assert window_mb * _MIB <= ahead <= at_most * _MIB, f"{ahead / _MIB:.2f} MiB ahead"
    assert [r.message for r in results] == ["accepted", "accepted"]


def test_the_window_turns_off_the_bdp_probe_and_zero_leaves_it_on() -> None:
    fixed = dict(server_options(ServerConfig(limits=Limits(upload_window_mb=0.5))))
    grown = dict(server_options(ServerConfig(limits=Limits(upload_window_mb=0))))
    assert fixed["grpc.http2.bdp_probe"] == 0
    assert fixed["grpc.http2.lookahead_bytes"] == 512 << 10
    assert "grpc.http2.bdp_probe" not in grown and "grpc.http2.lookahead_bytes" not in grown
    assert Limits().upload_window_mb == 1.0


@pytest.mark.parametrize("bad", [-1.0, 0.01, 2048.0, float("nan")])
def test_an_upload_window_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="upload_window_mb must be 0"):
        Limits(upload_window_mb=bad)
