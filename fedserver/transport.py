"""The gRPC face of the server: the only server module that imports the generated code.

Handlers translate wire messages to the coordinator's domain types and back. A domain error
reaches the client as the status code and ``fedrl-error`` name of its ``refusal`` (the shared
vocabulary, ``fedrl.errors.Refusal``), with a message a person can act on; the global model
stays untouched. Anything else a handler raises is logged with its traceback and answered
``INTERNAL`` without details.

Every call is authenticated first (``fedserver.auth``: the mTLS certificate or the bearer
token), then authorised against the ids it names, then admitted by the limits
(``fedserver.limits``: calls and uploads per identity, upload memory, join rate). Transfers
have deadlines: an upload that sends nothing for ``stream_idle_timeout`` is cut and its file
deleted, and no upload or download lasts longer than its timeout. The connection-level limits
(keepalive, idle and maximum age, streams per connection) are gRPC channel options.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, cast

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio

from fedrl.codec import Assembler, PayloadError, iter_chunk_parts, validate_meta
from fedrl.pem import tls_file_problem
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import (
    ERROR_METADATA_KEY,
    SMALL_EXCHANGE_BYTES,
    chunk_list_parser,
    chunk_list_parts,
    chunk_parser,
    encode_data_chunk,
    meta_from_pb,
    meta_to_pb,
    serialize_chunk,
)
from fedserver import errors
from fedserver.auth import Action, Authenticator, AuthMode, Identity, authorize, bearer_token
from fedserver.config import FileOptionError, ServerConfig
from fedserver.coordinator import Coordinator, ModelSnapshot, Status, UpdateHeader
from fedserver.limits import CallLimiter, JoinLimiter, TransferQueue
from fedserver.logfmt import LogBudget, log_event
from fedserver.metrics import Metrics
from fedserver.store import TensorFileWriter

log = logging.getLogger("fedserver")

SERVICE_NAME = "fedrl.v1.Federation"
_HEADER_ROOM = 1 << 20
"""Largest message = one data chunk plus this (an update header describing many tensors)."""
_REFRESH_SECONDS = 0.5
"""How often the credentials are re-read from the database (revocation without restart)."""
_REJECTIONS_LOGGED_PER_SECOND = 20.0
_REJECTIONS_BURST = 200
"""``request_rejected`` lines: a burst of 200, then 20 a second; the next line logged says how
many were not (``not_logged_before``); the metrics count every one."""
_MAP_MIN_BYTES = 1 << 20
"""Uploads from this size on are mapped from their file instead of copied into a buffer
(below it, mapping a file costs more system calls than the copy it saves)."""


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
T = TypeVar("T")


class FederationServicer(pb_grpc.FederationServicer):
    """Implements ``fedrl.v1.Federation`` on top of a ``Coordinator``."""

    def __init__(
        self,
        coordinator: Coordinator,
        authenticator: Authenticator,
        metrics: Metrics | None = None,
    ) -> None:
        self.coord = coordinator
        self.auth = authenticator
        self.metrics = metrics
        lim = coordinator.config.limits
        self.limits = lim
        self.calls = CallLimiter(lim.calls_per_identity, "calls")
        self.uploads = CallLimiter(lim.uploads_per_identity, "uploads")
        self.upload_memory = TransferQueue(int(lim.upload_memory_mb * (1 << 20)))
        self.joins = JoinLimiter(
            lim.join_rate, lim.join_burst, lim.joins_per_identity, lim.identity_join_interval
        )
        self._encoding: tuple[ModelSnapshot, list[bytes]] | None = None
        self.download_memory = TransferQueue(int(lim.download_memory_mb * (1 << 20)))
        self._rejections_logged = LogBudget(_REJECTIONS_LOGGED_PER_SECOND, _REJECTIONS_BURST)

    # -- plumbing -----------------------------------------------------------------------------
    async def _guard(self, context: grpc.aio.ServicerContext[Any, Any], call: Awaitable[R]) -> R:
        try:
            return await call
        except errors.FederationError as exc:
            await self._abort(context, exc)
        except Exception:
            log.exception("internal_error")
            await context.abort(grpc.StatusCode.INTERNAL, "internal server error (logged)")
        raise AssertionError("unreachable")  # abort() always raises

    async def _abort(
        self, context: grpc.aio.ServicerContext[Any, Any], exc: errors.FederationError
    ) -> None:
        code = exc.refusal.code
        if self.metrics:
            self.metrics.rejected_request(code.name)
        dropped = self._rejections_logged.take()  # (anyone can cause these: a bounded rate)
        if dropped is not None:
            extra = {"not_logged_before": dropped} if dropped else {}
            log_event(
                log,
                "request_rejected",
                level=logging.WARNING,
                code=code.name,
                error=type(exc).__name__,
                message=_bounded(str(exc)),
                **extra,
            )
        await context.abort(
            code, str(exc), trailing_metadata=((ERROR_METADATA_KEY, exc.refusal.wire_name),)
        )

    def _identify(self, context: grpc.aio.ServicerContext[Any, Any]) -> Identity:
        token = _token_in(context.invocation_metadata())
        pem = None
        if self.auth.mode == "mtls":
            certs = context.auth_context().get("x509_pem_cert") or [b""]
            pem = next(iter(certs))
        return self.auth.identify(token, pem)

    def gate(self) -> grpc.aio.ServerInterceptor | None:
        """What refuses a stranger when its call's headers arrive, for a server of bearer
        tokens (None for the other modes: an mTLS stranger opens no stream, and mode
        ``none`` has no strangers). See :class:`_StrangerGate`."""
        return _StrangerGate(self) if self.auth.mode == "token" else None

    def _caller(
        self,
        context: grpc.aio.ServicerContext[Any, Any],
        action: Action,
        requested: str,
        identity: Identity | None = None,
    ) -> tuple[str, str]:
        """Authenticate (unless done), authorise ``action`` on ``requested``; returns the
        client id to act as and the key its calls are counted under."""
        identity = identity or self._identify(context)
        client_id = authorize(identity, action, requested)
        if identity.role == "robot":
            self.coord.touch(client_id)
            # and again when the call ends: a long-poll is a robot that is there
            context.add_done_callback(lambda _: self.coord.touch(client_id))
        return client_id, identity.id if identity.method != "none" else client_id

    # -- RPCs ---------------------------------------------------------------------------------
    async def Join(
        self, request: pb.JoinRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.JoinResponse:
        async def run() -> pb.JoinResponse:
            client_id, key = self._caller(context, "join", request.client_id)
            with self.calls.hold(key):
                self.joins.admit(client_id)
                caps = dict(request.capabilities)
                result = await asyncio.shield(self.coord.join(client_id, caps))
            return self._join_response(result.global_version, result.rejoined)

        return await self._guard(context, run())

    def _join_response(self, version: int, rejoined: bool) -> pb.JoinResponse:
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
                max_num_samples=cfg.max_num_samples,
            ),
            global_version=version,
            rejoined=rejoined,
        )

    async def DownloadModel(
        self, request: pb.DownloadRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> None:
        """Written with ``context.write`` rather than as a generator, so its deadline covers
        every write (a client that stops reading cannot hold the call open)."""

        async def run() -> None:
            client_id, key = self._caller(context, "download", request.client_id)
            await self._download(request, context, client_id, key)

        await self._guard(context, run())

    async def _download(
        self,
        request: pb.DownloadRequest,
        context: grpc.aio.ServicerContext[Any, Any],
        client_id: str,
        key: str,
    ) -> None:
        with self.calls.hold(key):
            try:
                async with asyncio.timeout(self.limits.download_timeout):
                    await self._send_model(request, context, client_id)
            except TimeoutError:
                raise errors.TransferTimeoutError(
                    f"the download took longer than {self.limits.download_timeout:g} s "
                    "(download_timeout); it was cut"
                ) from None

    async def _send_model(
        self,
        request: pb.DownloadRequest,
        context: grpc.aio.ServicerContext[Any, Any],
        client_id: str,
    ) -> None:
        found = await self._resolve(request, client_id)
        if isinstance(found, pb.ModelChunk):
            await context.write(found)
            return
        async with self.download_memory.hold(found.meta.total_bytes):
            for message in self._encoded(found):
                await context.write(message)
        if self.metrics:
            self.metrics.model_sent(found.meta.total_bytes)

    async def _resolve(
        self, request: pb.DownloadRequest, client_id: str
    ) -> ModelSnapshot | pb.ModelChunk:
        """What a download of ``request`` answers (after its long-poll): the version to
        send, or the NotModified message that stands for it."""
        snapshot = await self.coord.wait_for_version(
            request.after_version,
            request.wait_seconds,
            selected=client_id if request.only_if_selected else "",
        )
        if snapshot is None:
            return pb.ModelChunk(
                not_modified=pb.NotModified(
                    current_version=self.coord.version, run_complete=self.coord.run_complete
                )
            )
        if (
            request.only_if_selected
            and not snapshot.run_complete
            and self.coord.left_out(client_id, snapshot.version)
        ):  # (a robot the round did not sample needs to know of the version, not its weights)
            return pb.ModelChunk(
                not_modified=pb.NotModified(
                    current_version=snapshot.version, run_complete=False, not_selected=True
                )
            )
        return snapshot

    def _encoded(self, snapshot: ModelSnapshot) -> list[bytes]:
        """The download's messages (header, then data chunks) as wire bytes, encoded once
        per published version and shared by every robot that downloads it."""
        cached = self._encoding
        if cached is not None and cached[0] is snapshot:
            return cached[1]
        header = pb.ModelChunk(
            header=pb.ModelHeader(
                version=snapshot.version,
                round=snapshot.round,
                payload=meta_to_pb(snapshot.meta),
                run_complete=snapshot.run_complete,
            )
        )
        chunks = iter_chunk_parts(snapshot.views, self.coord.config.chunk_bytes)
        messages = [header.SerializeToString(), *(encode_data_chunk(p) for p in chunks)]
        self._encoding = (snapshot, messages)
        return messages

    async def UploadUpdate(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk | memoryview],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> pb.UploadResponse:
        async def run() -> pb.UploadResponse:
            response, _, _ = await self._timed_upload(request_iterator, context, exchange=False)
            return response

        return await self._guard(context, run())

    async def Exchange(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk | memoryview],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> None:
        """UploadUpdate, then DownloadModel of ``UpdateHeader.next``, in one call: a robot
        that uploads and then waits for the next version costs the server one call setup,
        one authentication and one stream instead of two of each per round."""

        async def run() -> None:
            response, following, (client_id, key) = await self._timed_upload(
                request_iterator, context, exchange=True
            )
            await context.write(pb.ModelChunk(uploaded=response))
            await self._download(following, context, client_id, key)

        await self._guard(context, run())

    async def ExchangeSmall(
        self,
        request: list[pb.UpdateChunk | memoryview],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> bytes:
        """Exchange with the update in one message and the answer in another: for small
        models, where a unary call costs gRPC Python about half of a bidirectional one.

        The answer never fails once the update is taken in: if the download half is
        refused or times out, or the version has more than ``SMALL_EXCHANGE_BYTES``, the
        answer is ``uploaded`` alone and the robot downloads as usual. (The answer is built
        in memory, at most one small model per call, outside ``download_memory_mb``.)
        """

        async def run() -> bytes:
            response, following, (client_id, key) = await self._timed_upload(
                _Arrived(request), context, exchange=True
            )
            answer: list[list[bytes]] = [[pb.ModelChunk(uploaded=response).SerializeToString()]]
            found: ModelSnapshot | pb.ModelChunk | None = None
            try:
                with self.calls.hold(key):
                    async with asyncio.timeout(self.limits.download_timeout):
                        found = await self._resolve(following, client_id)
            except (errors.FederationError, TimeoutError) as exc:
                log_event(
                    log,
                    "exchange_download_skipped",
                    level=logging.WARNING,
                    client=client_id,
                    error=type(exc).__name__,
                    message=str(exc),
                )
            if isinstance(found, pb.ModelChunk):
                answer.append([found.SerializeToString()])
            elif found is not None and found.meta.total_bytes <= SMALL_EXCHANGE_BYTES:
                answer += ([m] for m in self._encoded(found))
                if self.metrics:
                    self.metrics.model_sent(found.meta.total_bytes)
            return b"".join(chunk_list_parts(answer))

        return await self._guard(context, run())

    async def _timed_upload(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk | memoryview],
        context: grpc.aio.ServicerContext[Any, Any],
        *,
        exchange: bool,
    ) -> tuple[pb.UploadResponse, pb.DownloadRequest, tuple[str, str]]:
        try:
            async with asyncio.timeout(self.limits.upload_timeout):
                return await self._upload(request_iterator, context, exchange)
        except TimeoutError:
            raise errors.TransferTimeoutError(
                f"the upload took longer than {self.limits.upload_timeout:g} s "
                "(upload_timeout); it was cut, nothing was kept"
            ) from None

    async def _upload(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk | memoryview],
        context: grpc.aio.ServicerContext[Any, Any],
        exchange: bool,
    ) -> tuple[pb.UploadResponse, pb.DownloadRequest, tuple[str, str]]:
        """Take in one update; returns the answer, the header's ``next`` download (checked
        and authorised here, before any data is read, when ``exchange``) and the caller's
        client id and limiter key."""
        identity = self._identify(context)  # before reading anything a stranger sends
        first = await self._next_message(request_iterator)
        if not isinstance(first, pb.UpdateChunk) or first.WhichOneof("kind") != "header":
            raise errors.InvalidUpdateError("an upload must start with an UpdateHeader message")
        action: Action = (
            "upload_initial" if first.header.kind == pb.UPDATE_KIND_INITIAL else "upload_trained"
        )
        client_id, key = self._caller(context, action, first.header.client_id, identity)
        following = first.header.next
        if exchange:
            if not first.header.HasField("next"):
                raise errors.InvalidUpdateError(
                    "Exchange needs UpdateHeader.next (the download to run after the upload); "
                    "use UploadUpdate to upload alone"
                )
            if authorize(identity, "download", following.client_id) != client_id:
                raise errors.InvalidUpdateError(
                    "UpdateHeader.next.client_id names another client than the upload"
                )
        header = _update_header(first.header, client_id)
        with self.calls.hold(key), self.uploads.hold(key):
            checked_at = self.coord.updates_saved
            early = self.coord.check_header(header)
            if early is not None:  # a retry of an accepted update: do not read it again
                answer = _upload_response(early.round, early.global_version, True, early.message)
                return answer, following, (client_id, key)
            try:  # (before memory is reserved for the size it claims)
                validate_meta(header.meta, max_bytes=self.coord.config.max_upload_bytes)
            except PayloadError as exc:
                raise errors.InvalidUpdateError(str(exc)) from exc
            async with self.upload_memory.hold_within(
                header.meta.total_bytes, self.limits.upload_queue_wait, "the server's upload memory"
            ):
                # The update's file fills as chunks arrive, so its write overlaps the transfer,
                # and its arrays are mapped from it (no copy in memory); it is committed only
                # if the update is accepted as sent.
                written = _storage(self.coord.open_update_file, header)
                try:
                    assembler = Assembler(
                        header.meta,
                        max_bytes=self.coord.config.max_upload_bytes,
                        keep=written is None or header.meta.total_bytes < _MAP_MIN_BYTES,
                        borrow=True,  # (the coordinator only reads an update's arrays)
                    )
                except PayloadError as exc:
                    if written is not None:
                        written.abort()
                    raise errors.InvalidUpdateError(str(exc)) from exc
                handed_over = False
                try:
                    arrays = await self._receive(request_iterator, assembler, written)
                    handed_over = True
                    # the update's fate is decided whole, even if the client goes away now
                    result = await asyncio.shield(self._submit(header, arrays, written, checked_at))
                finally:
                    if written is not None and not handed_over:
                        written.abort()
        answer = _upload_response(
            result.round, result.global_version, result.duplicate, result.message
        )
        return answer, following, (client_id, key)

    async def _receive(
        self,
        request_iterator: AsyncIterator[pb.UpdateChunk | memoryview],
        assembler: Assembler,
        written: TensorFileWriter | None,
    ) -> dict[str, Any]:
        try:
            while (message := await self._next_message(request_iterator)) is not None:
                if isinstance(message, memoryview):
                    data: memoryview | bytes = message
                elif message.WhichOneof("kind") == "data":  # (data among other fields)
                    data = message.data
                else:
                    raise errors.CorruptTransferError("a second header arrived mid-transfer")
                assembler.feed(data)
                if written is not None:
                    _storage(written.write, data)
            assembler.verify()
            if written is not None and assembler.meta.total_bytes >= _MAP_MIN_BYTES:
                return written.arrays()
            return assembler.finish()
        except PayloadError as exc:
            raise errors.CorruptTransferError(str(exc)) from exc

    async def _next_message(
        self, request_iterator: AsyncIterator[pb.UpdateChunk | memoryview]
    ) -> pb.UpdateChunk | memoryview | None:
        if isinstance(request_iterator, _Arrived):
            return request_iterator.next_now()
        idle = self.limits.stream_idle_timeout
        try:
            async with asyncio.timeout(idle):
                message = await anext(request_iterator, None)
            if isinstance(message, _Malformed):
                raise errors.InvalidUpdateError(f"a malformed message: {message.reason}")
            return message
        except TimeoutError:
            raise errors.TransferTimeoutError(
                f"the upload sent nothing for {idle:g} s (stream_idle_timeout); it was cut, "
                "nothing was kept"
            ) from None

    async def _submit(
        self,
        header: UpdateHeader,
        arrays: dict[str, Any],
        written: TensorFileWriter | None,
        checked_at: int,
    ) -> Any:
        try:
            return await self.coord.submit(header, arrays, written, checked_at=checked_at)
        finally:
            if written is not None:
                written.abort()  # a no-op once committed

    async def GetStatus(
        self, request: pb.StatusRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.StatusResponse:
        async def run() -> pb.StatusResponse:
            client_id, key = self._caller(context, "status", request.client_id)
            with self.calls.hold(key):
                return _status_to_pb(self.coord.status(client_id))

        return await self._guard(context, run())

    async def Leave(
        self, request: pb.LeaveRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> pb.LeaveResponse:
        async def run() -> pb.LeaveResponse:
            client_id, key = self._caller(context, "leave", request.client_id)
            with self.calls.hold(key):
                await asyncio.shield(self.coord.leave(client_id, request.reason))
            return pb.LeaveResponse()

        return await self._guard(context, run())


class _Arrived(AsyncIterator[T]):
    """ExchangeSmall's chunks as the request stream the upload path reads: all arrived, so
    read without the idle timeout each message of a real stream waits under."""

    def __init__(self, items: list[T]) -> None:
        self._items = iter(items)

    async def __anext__(self) -> T:
        try:
            return next(self._items)
        except StopIteration:
            raise StopAsyncIteration from None

    def next_now(self) -> T | None:
        return next(self._items, None)


def _storage(fn: Callable[..., T], *args: Any) -> T:
    """Call a file operation of the upload path; disk errors become ``StorageError``."""
    try:
        return fn(*args)
    except OSError as exc:
        log_event(log, "storage_error", level=logging.ERROR, error=f"{type(exc).__name__}: {exc}")
        raise errors.StorageError(
            "the server could not store the upload (disk full or an I/O error); "
            "nothing was kept: retry later"
        ) from exc


def _update_header(h: pb.UpdateHeader, client_id: str) -> UpdateHeader:
    kind = _UPDATE_KIND.get(h.kind)
    if kind is None:
        raise errors.InvalidUpdateError("UpdateHeader.kind must be TRAINED or INITIAL")
    try:
        meta = meta_from_pb(h.payload)
    except PayloadError as exc:
        raise errors.InvalidUpdateError(str(exc)) from exc
    return UpdateHeader(
        client_id=client_id,
        update_id=h.update_id,
        kind=kind,
        base_version=h.base_version,
        num_samples=h.num_samples,
        metrics=dict(h.metrics),
        meta=meta,
    )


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
        not_selected=s.not_selected,
        cohort_size=s.cohort_size,
    )


def _token_in(metadata: Any) -> str | None:
    """The bearer token in a call's metadata (None if it sent none)."""
    token = None
    for key, value in metadata or ():
        if key == "authorization":
            token = bearer_token(value if isinstance(value, str) else value.decode())
    return token


class _StrangerGate(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """Token authentication at a call's headers, before gRPC reads any request.

    The handlers authenticate every call themselves, but gRPC runs a unary-request handler
    (every method but the uploads) only once the whole request has arrived. Without this
    gate a stranger could open calls and send nothing: each held one of the server's
    ``max_concurrent_rpcs`` slots until its connection's maximum age, or made gRPC keep a
    request it sent one byte short of complete, up to the message limit. A call without a
    valid token is answered here, through the handlers' refusal path (its status, its
    bounded log line, its metric), by a streaming handler that never reads its request: the
    call ends at once. A call with one goes on to its handler, which checks it again
    (microseconds) and authorises it. Only the federation service is gated: health checks
    stay open to anyone."""

    def __init__(self, servicer: FederationServicer) -> None:
        self._servicer = servicer
        self._prefix = f"/{SERVICE_NAME}/"

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        if handler_call_details.method.startswith(self._prefix):
            token = _token_in(handler_call_details.invocation_metadata)
            try:
                self._servicer.auth.identify(token, None)
            except errors.FederationError as exc:
                return self._refusal(exc)
            except Exception:  # (the credential database failing: as a handler would say)
                log.exception("internal_error")
                return self._refusal(None)
        return await continuation(handler_call_details)

    def _refusal(self, exc: errors.FederationError | None) -> grpc.RpcMethodHandler:
        """A handler that refuses the call with ``exc`` (None: INTERNAL, logged already)
        without reading its request."""
        servicer = self._servicer

        async def refuse(requests: Any, context: grpc.aio.ServicerContext[Any, Any]) -> None:
            if exc is None:
                await context.abort(grpc.StatusCode.INTERNAL, "internal server error (logged)")
            else:
                await servicer._abort(context, exc)

        return grpc.stream_stream_rpc_method_handler(refuse)


class RunningServer:
    """A started gRPC server with its health service; ``await stop()`` shuts it down."""

    def __init__(
        self,
        server: grpc.aio.Server,
        port: int,
        health: health_aio.HealthServicer,
        watcher: asyncio.Task[None] | None = None,
        auth: Authenticator | None = None,
    ):
        self.server = server
        self.port = port
        self.health = health
        self._watcher = watcher
        self._auth = auth

    async def stop(self, grace: float = 5.0) -> None:
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watcher
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)
        if self._auth is not None:
            self._auth.close()


class _CheckOnlyHealth(health_aio.HealthServicer):  # type: ignore[misc]
    """The gRPC health service with ``Check`` only. Health needs no credential (probes and load
    balancers call it), so its ``Watch`` would be a stream anyone may hold open for as long as
    they like, taking a call slot with no idle cut."""

    async def Watch(self, request: Any, context: Any) -> None:
        await context.abort(
            grpc.StatusCode.UNIMPLEMENTED, "Watch is not served here: poll Check instead"
        )


_LOGGED_MESSAGE_CHARS = 1000


def _bounded(message: str) -> str:
    """A refusal's message as logged: cut to 1,000 characters (the log budget counts lines)."""
    if len(message) <= _LOGGED_MESSAGE_CHARS:
        return message
    return message[:_LOGGED_MESSAGE_CHARS] + f"...({len(message)} chars)"


@dataclass(frozen=True)
class _Malformed:
    """What a request deserializer gives for bytes it cannot parse. gRPC runs deserializers
    before any handler, so before the caller is authenticated, and logs a traceback for each
    one that raises: anyone could fill the log. The handler refuses it instead, through the
    refusal path's bounded log (a stream's messages: ``_next_message``)."""

    reason: str


def _lenient(parse: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    def run(raw: bytes) -> Any:
        try:
            return parse(raw)
        except Exception as exc:  # (DecodeError, too many chunks, ...)
            return _Malformed(f"{type(exc).__name__}: {_bounded(str(exc))}")

    return run


def _refusing_malformed(
    servicer: FederationServicer, behaviour: Callable[[Any, Any], Awaitable[Any]]
) -> Callable[[Any, Any], Awaitable[Any]]:
    """``behaviour`` (a unary-request method), refusing a request that did not parse."""

    async def handle(request: Any, context: grpc.aio.ServicerContext[Any, Any]) -> Any:
        if isinstance(request, _Malformed):
            await servicer._abort(
                context, errors.InvalidRequestError(f"a malformed request: {request.reason}")
            )
        return await behaviour(request, context)

    return handle


_HANDLER_FACTORIES: dict[tuple[bool, bool], Callable[..., grpc.RpcMethodHandler]] = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


def add_federation_servicer(servicer: FederationServicer, server: grpc.aio.Server) -> None:
    """Register ``servicer`` for every method of ``fedrl.v1.Federation``.

    What the generated ``add_FederationServicer_to_server`` does, built from the service
    descriptor, except that DownloadModel's (and Exchange's) chunks may be pre-encoded bytes
    (:func:`fedrl.wire.encode_data_chunk`), which saves two copies of the model per download,
    and that UploadUpdate's (and Exchange's) data chunks arrive as views of the received bytes
    (:func:`fedrl.wire.chunk_parser`), which saves two more per upload. ExchangeSmall's
    messages are handled the same way (:func:`fedrl.wire.chunk_list_parser`).
    """
    service = pb.DESCRIPTOR.services_by_name["Federation"]
    handlers = {}
    for method in service.methods:
        request = getattr(pb, method.input_type.name)
        response = getattr(pb, method.output_type.name)
        factory = _HANDLER_FACTORIES[(method.client_streaming, method.server_streaming)]
        behaviour = getattr(servicer, method.name)
        handlers[method.name] = factory(
            behaviour if method.client_streaming else _refusing_malformed(servicer, behaviour),
            request_deserializer=_lenient(
                chunk_parser(pb.UpdateChunk)
                if method.name in ("UploadUpdate", "Exchange")
                else chunk_list_parser(pb.UpdateChunks, pb.UpdateChunk)
                if method.name == "ExchangeSmall"
                else request.FromString
            ),
            response_serializer=(
                serialize_chunk
                if method.name in ("DownloadModel", "Exchange", "ExchangeSmall")
                else response.SerializeToString
            ),
        )
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(service.full_name, handlers),)
    )
    server.add_registered_method_handlers(service.full_name, handlers)


def server_options(config: ServerConfig) -> list[tuple[str, int]]:
    """The gRPC channel arguments that bound what one connection may hold (config.limits)."""
    lim = config.limits
    ms = 1000
    max_message = max(config.chunk_bytes, 1 << 20) + _HEADER_ROOM
    return [
        ("grpc.so_reuseport", 0),  # a second server on the same port must fail to bind
        ("grpc.max_receive_message_length", max_message),
        ("grpc.max_send_message_length", max_message),
        # (the first is a soft limit, past which gRPC refuses at random; the second is hard)
        ("grpc.max_metadata_size", lim.max_metadata_bytes),
        ("grpc.absolute_max_metadata_size", lim.max_metadata_bytes),
        ("grpc.max_concurrent_streams", lim.max_streams_per_connection),
        ("grpc.keepalive_time_ms", int(lim.keepalive_time * ms)),
        ("grpc.keepalive_timeout_ms", int(lim.keepalive_timeout * ms)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", int(lim.min_ping_interval * ms)),
        ("grpc.http2.max_ping_strikes", 3),
        ("grpc.max_connection_idle_ms", int(lim.connection_idle * ms)),
        ("grpc.max_connection_age_ms", int(lim.connection_age * ms)),
        ("grpc.max_connection_age_grace_ms", int(lim.connection_age_grace * ms)),
        *upload_window_options(lim.upload_window_mb),
    ]


def upload_window_options(window_mb: float) -> list[tuple[str, int]]:
    """The options that fix each stream's receive window at ``window_mb`` (0: none, gRPC's
    BDP probe grows it). gRPC takes a fixed window from ``lookahead_bytes`` only with the
    probe off; the probe would otherwise raise it to 16 MiB per stream whatever the memory."""
    if window_mb == 0:
        return []
    return [("grpc.http2.bdp_probe", 0), ("grpc.http2.lookahead_bytes", int(window_mb * (1 << 20)))]


def check_tls_files(config: ServerConfig) -> None:
    """Check the server's certificate, its key and the client CA before binding, so that a
    broken file is reported as that (``FileOptionError``) and not as a port gRPC could not
    bind: each must be readable PEM, and the key the certificate's (:mod:`fedrl.pem`)."""
    if config.tls_cert is None or config.tls_key is None:
        return
    problem = tls_file_problem(
        ca=config.client_ca, cert=config.tls_cert, key=config.tls_key, server=True
    )
    if problem is not None:
        role, path, reason = problem
        raise FileOptionError(_TLS_KEYS[role], path, reason)


_TLS_KEYS = {"ca": "client_ca", "cert": "tls_cert", "key": "tls_key"}
"""The server's option for each of :func:`fedrl.pem.tls_file_problem`'s roles."""


def _server_credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    if config.tls_cert is None or config.tls_key is None:
        return None
    check_tls_files(config)
    try:
        chain = config.tls_cert.read_bytes()
        key = config.tls_key.read_bytes()
        ca = config.client_ca.read_bytes() if config.client_ca is not None else None
    except OSError as exc:
        raise OSError(f"cannot read the TLS files: {exc}") from exc
    return grpc.ssl_server_credentials(
        [(key, chain)], root_certificates=ca, require_client_auth=ca is not None
    )


def _warn_insecure(config: ServerConfig) -> None:
    """Say loudly what an explicit insecure choice exposes."""
    if not config.tls and not config.loopback:
        log_event(
            log,
            "INSECURE_PLAINTEXT",
            level=logging.WARNING,
            listen=config.listen,
            note="--insecure: no TLS on a network address; anyone on the network can read "
            "the models and the robots' tokens, and impersonate the server",
        )
    if config.auth_mode == "none":
        log_event(
            log,
            "AUTHENTICATION_DISABLED",
            level=logging.WARNING,
            listen=config.listen,
            note="auth = none: every caller is whoever it claims to be and may upload the "
            "initial model; use only for experiments on one machine",
        )
    if not config.norm_bound:
        log_event(
            log,
            "norm_bound_off",
            level=logging.WARNING,
            note="norm_bound = 0: one robot's update may be arbitrarily large",
        )


def make_authenticator(config: ServerConfig) -> Authenticator:
    """The authenticator ``config`` asks for, on the state directory's credential tables."""
    from fedserver.auth import CredentialDB

    mode = config.auth_mode
    if mode == "none":
        return Authenticator("none")
    parse = None
    if mode == "mtls":
        from fedserver.certs import parse_peer_certificate

        parse = parse_peer_certificate
    return Authenticator(
        cast("AuthMode", mode), CredentialDB(config.state_dir), parse_certificate=parse
    )


async def _watch_credentials(auth: Authenticator, coordinator: Coordinator) -> None:
    """Re-read the credentials twice a second; deregister robots whose were revoked."""
    while True:
        await asyncio.sleep(_REFRESH_SECONDS)
        try:
            auth.refresh()  # a cheap query unless the credentials changed
            revoked = auth.take_revoked()
            if not revoked:
                continue
            # (only what predates each revocation: a robot re-admitted since, with a new
            # credential, keeps what it sent with that one)
            when = auth.revocations()
            before = {i: when.get(i, math.inf) for i in revoked}
            if not await coordinator.revoke(revoked, before=before):
                auth.give_back_revoked(revoked)  # (logged: tried again at the next refresh)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("credential_refresh_failed")


async def serve(
    coordinator: Coordinator,
    listen: str | None = None,
    *,
    authenticator: Authenticator | None = None,
    metrics: Metrics | None = None,
    on_ready: Callable[[int], None] | None = None,
) -> RunningServer:
    """Bind ``listen`` (default: the config's), start serving, mark the health service
    SERVING. ``authenticator`` defaults to :func:`make_authenticator` of the config."""
    config = coordinator.config
    listen = listen or config.listen
    auth = authenticator or make_authenticator(config)
    servicer = FederationServicer(coordinator, auth, metrics)
    gate = servicer.gate()
    server = grpc.aio.server(
        options=server_options(config),
        maximum_concurrent_rpcs=config.limits.max_concurrent_rpcs,
        interceptors=None if gate is None else [gate],
    )
    add_federation_servicer(servicer, server)
    health = _CheckOnlyHealth()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    credentials = _server_credentials(config)
    try:
        if credentials is None:
            port = server.add_insecure_port(listen)
        else:
            port = server.add_secure_port(listen, credentials)
    except RuntimeError:  # grpc's "Failed to bind"
        port = 0
    if port == 0:
        raise OSError(f"cannot listen on {listen} (address in use or not available)")
    _warn_insecure(config)
    # revocations this server did not see happen (made while it was down, or in the half
    # second before it stopped): what their robots sent before them is not trusted either
    revocations = auth.revocations()
    if revocations and not await coordinator.revoke(set(revocations), before=revocations):
        raise OSError("cannot apply the credential revocations to the state (see revoke_failed)")
    await server.start()
    watcher = asyncio.create_task(_watch_credentials(auth, coordinator), name="credentials")
    for name in ("", SERVICE_NAME):
        await health.set(name, health_pb2.HealthCheckResponse.SERVING)
    if on_ready is not None:
        on_ready(port)
    return RunningServer(server, port, health, watcher, auth if authenticator is None else None)
