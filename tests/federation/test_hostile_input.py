"""What a hostile peer can send costs the receiver little: requests that cannot be parsed,
headers of absurd sizes, log and metric names. Real gRPC on 127.0.0.1 where a server is
involved."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import make_model
from grpc_health.v1 import health_pb2, health_pb2_grpc

import fedrl.wire
from fedclient.client import InvalidRequestError
from fedclient.transport import Transport, TransportError, _translate
from fedrl.codec import MAX_TENSORS, PayloadError, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import MAX_SMALL_CHUNKS, chunk_list_parser, meta_from_pb, meta_to_pb
from fedserver.config import Limits
from fedserver.logfmt import _text_value

EMPTY_CHUNK = b"\x0a\x00"  # an UpdateChunks / ModelChunks entry of zero bytes
BOMB = EMPTY_CHUNK * (((2 << 20) - 16) // 2)  # ~1M chunks within the 2 MiB message limit


@pytest.fixture
def built(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """One entry per chunk ``fedrl.wire``'s parsers build (what a message costs)."""
    calls: list[int] = []
    real = fedrl.wire._parse_chunk

    def counting(*args: Any) -> Any:
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(fedrl.wire, "_parse_chunk", counting)
    return calls


def _raw(channel: grpc.aio.Channel, method: str) -> Any:
    return channel.unary_unary(
        f"/fedrl.v1.Federation/{method}",
        request_serializer=lambda b: b,
        response_deserializer=lambda b: b,
    )


@pytest.mark.parametrize(
    "raw",
    [BOMB, EMPTY_CHUNK * 100_000 + b"\x10\x01"],  # (the second parsed by protobuf: field 2)
    ids=["fast path", "protobuf path"],
)
def test_a_message_of_a_million_chunks_is_refused_before_they_are_built(
    raw: bytes, built: list[int]
) -> None:
    parse = chunk_list_parser(pb.UpdateChunks, pb.UpdateChunk)
    with pytest.raises(ValueError, match=f"at most {MAX_SMALL_CHUNKS}"):
        parse(raw)
    assert len(built) <= MAX_SMALL_CHUNKS


def test_a_header_of_too_many_tensors_is_refused_as_it_is_read() -> None:
    payload = pb.Payload(
        tensors=[pb.TensorSpec(name="", dtype="<f4") for _ in range(MAX_TENSORS + 1)]
    )
    with pytest.raises(PayloadError, match=f"at most {MAX_TENSORS}"):
        meta_from_pb(payload)


async def test_requests_that_do_not_parse_are_refused_without_a_traceback(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a server at version 0 and a robot; the same robot's credential on raw calls
    # (a stranger's are refused before they are parsed: test_stranger_gate.py)
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(make_model(0))
        robot = srv.client("r")
        await robot.join()
        codes = []
        # Execute: ~1M empty chunks to ExchangeSmall, garbage to Join
        with caplog.at_level(logging.INFO):
            async with srv.channel() as channel:
                for method, raw in (("ExchangeSmall", BOMB), ("Join", b"\xff\xff\xff")):
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await _raw(channel, method)(raw, timeout=30, metadata=srv.metadata("r"))
                    codes.append(info.value.code())
            # the server still serves the robot's exchange
            _, following = await robot.push_and_pull(
                make_model(0), base_version=0, num_samples=1, update_id="u1", wait=10
            )
        await robot.close()
    # Assert: refused as bad requests through the refusal log; nothing logged a traceback
    assert codes == [grpc.StatusCode.INVALID_ARGUMENT] * 2
    assert getattr(following, "version", None) == 1
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    rejected = [r for r in caplog.records if r.getMessage() == "request_rejected"]
    assert len(rejected) == 2


async def _upload(srv: Any, messages: list[Any], client: str = "a") -> grpc.aio.AioRpcError:
    async def gen() -> AsyncIterator[Any]:
        for m in messages:
            yield m

    async with srv.channel() as channel:
        stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await stub.UploadUpdate(gen(), timeout=20, metadata=srv.metadata(client))
    return info.value


def _trained_header(payload: pb.Payload) -> pb.UpdateChunk:
    return pb.UpdateChunk(
        header=pb.UpdateHeader(
            client_id="a",
            update_id="u-big",
            kind=pb.UPDATE_KIND_TRAINED,
            base_version=0,
            num_samples=1,
            payload=payload,
        )
    )


async def test_a_header_of_many_unknown_tensors_gets_a_short_refusal(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a robot whose header names 5,000 tensors the model does not have
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(make_model(0))
        await srv.client("a").join()
        meta, _ = prepare({f"t{i:05d}": np.zeros(1, np.float32) for i in range(5000)})
        # Execute
        with caplog.at_level(logging.INFO, logger="fedserver"):
            error = await _upload(srv, [_trained_header(meta_to_pb(meta))])
    # Assert: a bad request (not a retryable, trailer-less RESOURCE_EXHAUSTED) whose message
    # and log line quote a few names, not all
    logged = [r for r in caplog.records if r.getMessage() == "request_rejected"]
    message = logged[-1].__dict__["fedrl_fields"]["message"]
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "(4995 more)" in (error.details() or "") and len(error.details() or "") < 1000
    assert len(message) < 1000


async def test_a_header_claiming_more_bytes_than_its_tensors_waits_for_no_memory(
    server_factory: Any,
) -> None:
    # Prepare: 1 MiB of upload memory, part of it held by robot b's upload, which stalls
    # after its first chunk; robot a's header has the model's layout but claims 1 GiB
    limits = Limits(upload_memory_mb=1.0, upload_queue_wait=5.0)
    async with server_factory(rounds=2, min_clients=2, limits=limits) as srv:
        model = make_model(0)
        await srv.publish_initial(model)
        for name in ("a", "b"):
            await srv.client(name).join()
        meta, views = prepare(model)
        release = asyncio.Event()

        async def stalled() -> AsyncIterator[Any]:
            yield pb.UpdateChunk(
                header=pb.UpdateHeader(
                    client_id="b",
                    update_id="u-b",
                    kind=pb.UPDATE_KIND_TRAINED,
                    base_version=0,
                    num_samples=1,
                    payload=meta_to_pb(meta),
                )
            )
            yield pb.UpdateChunk(data=bytes(views[0][:8]))
            await release.wait()

        lie = meta_to_pb(meta)
        lie.total_bytes = 1 << 30
        async with srv.channel() as channel:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            held = stub.UploadUpdate(stalled(), timeout=30, metadata=srv.metadata("b"))
            for _ in range(250):  # (bounded: until b's upload is in, its memory held)
                if any(srv.coordinator.store.updates.iterdir()):
                    break
                await asyncio.sleep(0.02)
            # Execute
            error = await _upload(srv, [_trained_header(lie)])
            release.set()
            held.cancel()
    # Assert: refused for what it is, at once, not after queueing behind b for memory
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "tensors need" in (error.details() or "")


async def test_health_check_needs_no_credential_and_watch_is_not_served(
    server_factory: Any,
) -> None:
    async with server_factory(rounds=1) as srv, srv.channel() as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        checked = await stub.Check(health_pb2.HealthCheckRequest(), timeout=5)
        with pytest.raises(grpc.aio.AioRpcError) as info:
            async for _ in stub.Watch(health_pb2.HealthCheckRequest(), timeout=5):
                pass
    assert checked.status == health_pb2.HealthCheckResponse.SERVING
    assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_a_value_or_key_ending_in_a_newline_cannot_split_a_log_line() -> None:
    assert _text_value("sim\n") == '"sim\\n"'
    assert _text_value("sim") == "sim"


async def test_a_capability_key_ending_in_a_newline_is_refused(server_factory: Any) -> None:
    async with server_factory(rounds=1) as srv:
        robot = srv.client("r", capabilities={"bridge\n": "sim"})
        with pytest.raises(InvalidRequestError, match="capabilities"):
            await robot.join()
        await robot.close()


async def test_a_hostile_servers_answer_of_a_million_chunks_costs_the_robot_little(
    built: list[int],
) -> None:
    # Prepare: a "server" answering ExchangeSmall with ~1M empty chunks (2 MiB)
    async def exchange_small(request: bytes, context: Any) -> bytes:
        return BOMB

    handler = grpc.method_handlers_generic_handler(
        "fedrl.v1.Federation",
        {
            "ExchangeSmall": grpc.unary_unary_rpc_method_handler(
                exchange_small,
                request_deserializer=lambda b: b,
                response_serializer=lambda b: b,
            )
        },
    )
    server = grpc.aio.server()
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    transport = Transport(f"127.0.0.1:{port}")
    try:
        # Execute
        with pytest.raises(TransportError) as info:
            await transport.exchange(
                client_id="r",
                update_id="u1",
                weights={"w": np.ones(4, np.float32)},
                base_version=0,
                num_samples=1,
                metrics={},
                after_version=0,
                wait=0,
                only_if_selected=False,
                timeout=30,
                max_bytes=1 << 20,
            )
    finally:
        await transport.close()
        await server.stop(0)
    # Assert: a failed call, after building no more chunks than an answer may have
    assert info.value.code == grpc.StatusCode.DATA_LOSS
    assert len(built) <= MAX_SMALL_CHUNKS


def test_a_servers_message_is_logged_printable() -> None:
    exc = grpc.aio.AioRpcError(
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.aio.Metadata(),
        grpc.aio.Metadata(),
        details="refused\n2026-12-17 INFO fedclient: event=fake",
    )
    assert "\n" not in str(_translate(exc))
