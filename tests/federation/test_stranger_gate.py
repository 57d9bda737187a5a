"""Under token authentication a stranger is refused when its call's headers arrive, before it
sends (or while it withholds) a request: it can neither hold the server's call slots nor make
gRPC keep a request it sends slowly. Real server on 127.0.0.1, raw gRPC calls."""

from __future__ import annotations

import asyncio
import logging
import sqlite3
from collections.abc import AsyncIterator
from typing import Any

import grpc
import pytest
from fed_helpers import make_model
from sec_helpers import call

from fedrl.v1 import federation_pb2 as pb
from fedserver.auth import Authenticator
from fedserver.config import Limits

UNAUTHENTICATED = grpc.StatusCode.UNAUTHENTICATED
METHODS = [m.name for m in pb.DESCRIPTOR.services_by_name["Federation"].methods]


def _stalled(
    channel: grpc.aio.Channel,
    method: str,
    metadata: tuple[tuple[str, str], ...],
    held: asyncio.Event,
) -> Any:
    """A call of ``method`` that sends its headers and then nothing (its request never comes),
    whatever kind of call the method is."""

    async def nothing() -> AsyncIterator[bytes]:
        await held.wait()
        return
        yield b""  # (an async generator that never yields)

    open_call = channel.stream_stream(f"/fedrl.v1.Federation/{method}")
    return open_call(nothing(), timeout=8, metadata=metadata)


@pytest.mark.parametrize(
    "metadata",
    [(), (("authorization", "Bearer fedrl_guessed"),)],
    ids=["anonymous", "forged"],
)
async def test_a_stranger_is_refused_before_it_sends_its_request(
    server_factory: Any, caplog: pytest.LogCaptureFixture, metadata: tuple[tuple[str, str], ...]
) -> None:
    caplog.set_level(logging.WARNING, logger="fedserver")
    held = asyncio.Event()
    async with server_factory(rounds=2) as srv:
        await srv.publish_initial(make_model(3))
        async with srv.channel() as channel:
            calls = {m: _stalled(channel, m, metadata, held) for m in METHODS}
            try:
                # (on a server that reads a unary request first, these wait out the 8 s
                # deadline: DEADLINE_EXCEEDED)
                codes = {m: await c.code() for m, c in calls.items()}
            finally:
                held.set()
                for c in calls.values():
                    c.cancel()
        registered = srv.coordinator.status().registered_clients
    assert codes == dict.fromkeys(METHODS, UNAUTHENTICATED)
    refused = [r for r in caplog.records if r.getMessage() == "request_rejected"]
    assert len(refused) == len(METHODS)  # each logged once, through the bounded refusal log
    assert registered == 0


async def test_strangers_cannot_hold_the_call_slots_robots_need(server_factory: Any) -> None:
    slots = 16
    held = asyncio.Event()
    async with server_factory(rounds=2, limits=Limits(max_concurrent_rpcs=slots)) as srv:
        await srv.publish_initial(make_model(3))
        robot = srv.metadata("robot-a")
        async with srv.channel() as stranger, srv.channel() as channel:
            stalled = [_stalled(stranger, "Join", (), held) for _ in range(3 * slots)]
            answered = [asyncio.ensure_future(c.code()) for c in stalled]
            try:
                await asyncio.wait(answered, timeout=3)
                # the robot calls while the stranger's calls are still open (their deadline
                # is 8 s): on a server that let them wait for their requests, they held
                # every slot and the robot was told RESOURCE_EXHAUSTED
                joined = await call(channel, "Join", pb.JoinRequest(client_id="robot-a"), robot)
                status = await call(
                    channel, "GetStatus", pb.StatusRequest(client_id="robot-a"), robot
                )
                codes = await asyncio.gather(*answered)
            finally:
                held.set()
                for c in stalled:
                    c.cancel()
    assert (joined, status) == (grpc.StatusCode.OK, grpc.StatusCode.OK)
    assert codes == [UNAUTHENTICATED] * (3 * slots)


async def test_a_robot_with_its_token_is_let_through_to_its_request(server_factory: Any) -> None:
    """The gate only reads the headers: a robot's call that sends its request late is served."""
    async with server_factory(rounds=2) as srv:
        await srv.publish_initial(make_model(3))
        async with srv.channel() as channel:
            late = asyncio.Event()

            async def request() -> AsyncIterator[bytes]:
                await late.wait()
                yield pb.JoinRequest(client_id="robot-a").SerializeToString()

            join = channel.stream_stream("/fedrl.v1.Federation/Join")(
                request(), timeout=10, metadata=srv.metadata("robot-a")
            )
            await asyncio.sleep(0.5)
            late.set()
            answers = [pb.JoinResponse.FromString(raw) async for raw in join]
            code = await join.code()
    assert code == grpc.StatusCode.OK
    assert len(answers) == 1 and answers[0].config.rounds == 2


async def test_a_credential_database_that_fails_is_an_internal_error_logged(
    server_factory: Any, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    def failing(self: Any, token: str | None, peer_cert: bytes | None) -> Any:
        raise sqlite3.OperationalError("disk I/O error")

    caplog.set_level(logging.ERROR, logger="fedserver")
    async with server_factory(rounds=2) as srv:
        robot = srv.metadata("robot-a")
        async with srv.channel() as channel:
            monkeypatch.setattr(Authenticator, "identify", failing)
            code = await call(channel, "GetStatus", pb.StatusRequest(client_id="robot-a"), robot)
            monkeypatch.undo()
            after = await call(channel, "GetStatus", pb.StatusRequest(client_id="robot-a"), robot)
    # Assert: answered as a handler answers what it did not expect, with the traceback logged
    assert code == grpc.StatusCode.INTERNAL
    logged = [r for r in caplog.records if r.getMessage() == "internal_error"]
    assert len(logged) == 1 and logged[0].exc_info is not None
    assert "disk I/O error" in str(logged[0].exc_info[1])
    assert after == grpc.StatusCode.OK
