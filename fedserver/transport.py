"""The gRPC face of the server: the only server module that imports the generated code.

Handlers translate wire messages to the coordinator's domain types and back. A domain error
reaches the client as the status code and ``fedrl-error`` name of its ``refusal`` (the shared
vocabulary, ``fedrl.errors.Refusal``), with a message a person can act on; the global model
stays untouched.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Literal, TypeVar

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio

from fedrl.codec import Assembler, PayloadError, iter_chunk_parts
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import (
    ERROR_METADATA_KEY,
    MAX_MESSAGE_BYTES,
    encode_data_chunk,
    meta_from_pb,
    meta_to_pb,
    serialize_chunk,
)
from fedserver import errors
from fedserver.coordinator import Coordinator, Status, UpdateHeader
from fedserver.logfmt import log_event
from fedserver.metrics import Metrics

log = logging.getLogger("fedserver")

SERVICE_NAME = "fedrl.v1.Federation"

_ROUND_STATE = {
    "waiting_for_model": pb.ROUND_STATE_WAITING_FOR_MODEL,
    "open": pb.ROUND_STATE_OPEN,
    "complete": pb.ROUND_STATE_COMPLETE,
}

_UPDATE_KIND: dict[int, Literal["trained", "initial"]] = {
    pb.UPDATE_KIND_TRAINED: "trained",
    pb.UPDATE_KIND_INITIAL: "initial",
}

R = TypeVar("R")


class FederationServicer(pb_grpc.FederationServicer):
    """Implements ``fedrl.v1.Federation`` on top of a ``Coordinator``."""

    def __init__(self, coordinator: Coordinator, metrics: Metrics | None = None) -> None:
        self.coord = coordinator
        self.metrics = metrics

    async def _guard(self, context: grpc.aio.ServicerContext[Any, Any], call: Awaitable[R]) -> R:
        try:
            return await call
        except errors.FederationError as exc:
            await self._abort(context, exc)
            raise AssertionError("unreachable") from exc  # abort() always raises

    async def _abort(
        self, context: grpc.aio.ServicerContext[Any, Any], exc: errors.FederationError
    ) -> None:
        code = exc.refusal.code
        if self.metrics:
            self.metrics.rejected_request(code.name)
        log_event(
            log,
            "request_rejected",
            level=logging.WARNING,
            code=code.name,
            error=type(exc).__name__,
            message=str(exc),
        )
        await context.abort(
            code, str(exc), trailing_metadata=((ERROR_METADATA_KEY, exc.refusal.wire_name),)
        )

    async def Join(
        self, request: pb.JoinRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.JoinResponse:
        result = await self._guard(
            context, self.coord.join(request.client_id, dict(request.capabilities))
        )
        cfg = self.coord.config
        strategy = self.coord.strategy
        return pb.JoinResponse(
            config=pb.RunConfig(
                strategy=cfg.strategy,
                mode=pb.MODE_SYNCHRONOUS if strategy.synchronous else pb.MODE_ASYNCHRONOUS,
                min_clients=cfg.min_clients,
                rounds=cfg.rounds,
                round_deadline_seconds=cfg.round_deadline,
                strategy_config=strategy.client_config(),
                max_upload_bytes=cfg.max_upload_bytes,
                chunk_bytes=cfg.chunk_bytes,
            ),
            global_version=result.global_version,
            rejoined=result.rejoined,
        )

    async def DownloadModel(
        self, request: pb.DownloadRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> AsyncIterator[pb.ModelChunk | bytes]:
        snapshot = await self.coord.wait_for_version(request.after_version, request.wait_seconds)
        if snapshot is None:
            yield pb.ModelChunk(
                not_modified=pb.NotModified(
                    current_version=self.coord.version, run_complete=self.coord.run_complete
                )
            )
            return
        yield pb.ModelChunk(
            header=pb.ModelHeader(
                version=snapshot.version,
                round=snapshot.round,
                payload=meta_to_pb(snapshot.meta),
                run_complete=snapshot.run_complete,
            )
        )
        for parts in iter_chunk_parts(snapshot.views, self.coord.config.chunk_bytes):
            yield encode_data_chunk(parts)  # a pre-encoded ModelChunk
        if self.metrics:
            self.metrics.model_sent(snapshot.meta.total_bytes)

    async def UploadUpdate(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> pb.UploadResponse:
        async def run() -> pb.UploadResponse:
            header = await self._read_header(request_iterator)
            early = self.coord.check_header(header)
            if early is not None:  # a retry of an accepted update: do not read it again
                return _upload_response(early.round, early.global_version, True, early.message)
            try:
                assembler = Assembler(header.meta, max_bytes=self.coord.config.max_upload_bytes)
            except PayloadError as exc:
                raise errors.InvalidUpdateError(str(exc)) from exc
            # The update's file fills as chunks arrive, so its durable write overlaps the
            # transfer; it is committed only if the update is accepted as sent.
            written = self.coord.open_update_file(header)
            try:
                try:
                    async for message in request_iterator:
                        if message.WhichOneof("kind") != "data":
                            raise errors.CorruptTransferError(
                                "a second header arrived mid-transfer"
                            )
                        data = message.data
                        assembler.feed(data)
                        if written is not None:
                            written.write(data)
                    arrays = assembler.finish()
                except PayloadError as exc:
                    raise errors.CorruptTransferError(str(exc)) from exc
                result = await self.coord.submit(header, arrays, written)
            finally:
                if written is not None:
                    written.abort()
            return _upload_response(
                result.round, result.global_version, result.duplicate, result.message
            )

        return await self._guard(context, run())

    async def _read_header(self, request_iterator: AsyncIterator[pb.UpdateChunk]) -> UpdateHeader:
        first = None
        async for message in request_iterator:
            first = message
            break
        if first is None or first.WhichOneof("kind") != "header":
            raise errors.InvalidUpdateError("an upload must start with an UpdateHeader message")
        h = first.header
        kind = _UPDATE_KIND.get(h.kind)
        if kind is None:
            raise errors.InvalidUpdateError("UpdateHeader.kind must be TRAINED or INITIAL")
        return UpdateHeader(
            client_id=h.client_id,
            update_id=h.update_id,
            kind=kind,
            base_version=h.base_version,
            num_samples=h.num_samples,
            metrics=dict(h.metrics),
            meta=meta_from_pb(h.payload),
        )

    async def GetStatus(
        self, request: pb.StatusRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.StatusResponse:
        return _status_to_pb(self.coord.status(request.client_id))

    async def Leave(
        self, request: pb.LeaveRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.LeaveResponse:
        await self._guard(context, self.coord.leave(request.client_id, request.reason))
        return pb.LeaveResponse()


def _upload_response(round_: int, version: int, duplicate: bool, message: str) -> pb.UploadResponse:
    return pb.UploadResponse(
        round=round_, global_version=version, duplicate=duplicate, message=message
    )


def _status_to_pb(s: Status) -> pb.StatusResponse:
    return pb.StatusResponse(
        global_version=s.global_version,
        round=s.round,
        state=_ROUND_STATE[s.state],
        registered_clients=s.registered_clients,
        pending_updates=s.pending_updates,
        seconds_to_deadline=s.seconds_to_deadline,
        rounds_total=s.rounds_total,
        missed_rounds=s.missed_rounds,
        reported_this_round=s.reported_this_round,
        registered=s.registered,
    )


class RunningServer:
    """A started gRPC server with its health service; ``await stop()`` shuts it down."""

    def __init__(self, server: grpc.aio.Server, port: int, health: health_aio.HealthServicer):
        self.server = server
        self.port = port
        self.health = health

    async def stop(self, grace: float = 5.0) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)


_HANDLER_FACTORIES: dict[tuple[bool, bool], Callable[..., grpc.RpcMethodHandler]] = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


def add_federation_servicer(servicer: FederationServicer, server: grpc.aio.Server) -> None:
    """Register ``servicer`` for every method of ``fedrl.v1.Federation``.

    What the generated ``add_FederationServicer_to_server`` does, built from the service
    descriptor, except that DownloadModel's chunks may be pre-encoded bytes
    (:func:`fedrl.wire.encode_data_chunk`), which saves two copies of the model per download.
    """
    service = pb.DESCRIPTOR.services_by_name["Federation"]
    handlers = {}
    for method in service.methods:
        request = getattr(pb, method.input_type.name)
        response = getattr(pb, method.output_type.name)
        factory = _HANDLER_FACTORIES[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = factory(
            getattr(servicer, method.name),
            request_deserializer=request.FromString,
            response_serializer=(
                serialize_chunk if method.name == "DownloadModel" else response.SerializeToString
            ),
        )
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(service.full_name, handlers),)
    )
    server.add_registered_method_handlers(service.full_name, handlers)


async def serve(
    coordinator: Coordinator,
    listen: str,
    *,
    metrics: Metrics | None = None,
    on_ready: Callable[[int], None] | None = None,
) -> RunningServer:
    """Bind ``listen``, start serving, and mark the health service SERVING."""
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ]
    )
    servicer = FederationServicer(coordinator, metrics)
    add_federation_servicer(servicer, server)
    health = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    port = server.add_insecure_port(listen)
    if port == 0:
        raise OSError(f"cannot listen on {listen} (address in use or not available)")
    await server.start()
    for name in ("", SERVICE_NAME):
        await health.set(name, health_pb2.HealthCheckResponse.SERVING)
    if on_ready is not None:
        on_ready(port)
    return RunningServer(server, port, health)
