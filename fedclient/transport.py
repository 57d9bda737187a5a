"""The gRPC face of the client: the only client module that imports the generated code.

One call per RPC, no retries (``fedclient.client`` owns those). Server refusals arrive as
``RejectedError`` subclasses chosen from the ``fedrl-error`` trailing metadata the server sets
(the shared vocabulary ``fedrl.errors.Refusal``), so callers can tell a stale update from a
bad one without parsing messages; a server that is busy (a limit reached), cut a stalled
transfer or whose storage failed answers with a ``RetryLaterError``, which the client library
retries like a transport failure.

The channel is TLS when the credentials carry a CA (mTLS with a client certificate), and every
call carries the robot's token if it has one. Keepalive pings (every 30 s during a call) find
a half-open connection, so a call on a dead link fails instead of waiting for its deadline.
A call that moves a model may take its ``timeout`` (and long-poll) plus the model's bytes at
``min_transfer_rate`` (``fedrl.codec.transfer_seconds``): a download's deadline grows when its
header says how large the model is, so it is this module's, not gRPC's.
"""

from __future__ import annotations

import asyncio
import logging
import re
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import grpc
import numpy as np
import numpy.typing as npt

from fedclient.credentials import ClientCredentials
from fedrl.codec import (
    DEFAULT_MIN_TRANSFER_RATE,
    MAX_CHUNK_BYTES,
    MIN_CHUNK_BYTES,
    Assembler,
    BufferPool,
    PayloadError,
    PayloadMeta,
    iter_chunk_parts,
    prepare,
    transfer_seconds,
)
from fedrl.errors import Refusal
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import (
    ERROR_METADATA_KEY,
    SMALL_EXCHANGE_BYTES,
    chunk_list_parser,
    chunk_list_parts,
    chunk_parser,
    client_channel_options,
    data_chunk_parts,
    encode_data_chunk,
    meta_from_pb,
    meta_to_pb,
    serialize_chunk,
)

Arrays = dict[str, npt.NDArray[np.generic]]
log = logging.getLogger("fedclient")
T = TypeVar("T")
_SMALL_HEADER_BYTES = 64 << 10
"""An update whose header is larger (a model of very many tensors) goes in Exchange, which
sends the header as a message of its own."""


class FederationClientError(Exception):
    """Base class of everything the client library raises."""


class TransportError(FederationClientError):
    """The call failed in transit (server down, connection lost, deadline): retryable."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code


class CertificateError(FederationClientError):
    """The server's TLS certificate does not verify (issued for another name than the address
    the robot uses, or not signed by the CA it trusts): no retry can fix it."""


class RejectedError(FederationClientError):
    """The server refused the request; the message says why and what to do.

    ``refusal`` is the server's reason (``fedrl.errors.Refusal``; None if this client version
    does not know it); subclasses group the refusals a caller handles alike."""

    refusals: ClassVar[tuple[Refusal, ...]] = ()
    """The refusals this class stands for (the generic class: any other)."""

    def __init__(self, code: grpc.StatusCode, message: str, refusal: Refusal | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.refusal = refusal


class InvalidRequestError(RejectedError):
    """Bad input: wrong tensors, NaN/Inf, bad ids, oversized or corrupted payload."""

    refusals = (
        Refusal.INVALID_UPDATE,
        Refusal.PAYLOAD_TOO_LARGE,
        Refusal.CORRUPT_TRANSFER,
        Refusal.INVALID_REQUEST,
    )


class StaleUpdateError(RejectedError):
    """The update does not count: its base version is too old, or (a server sampling its
    robots) this robot is not in the round's cohort. Download the next model and train again."""

    refusals = (Refusal.STALE_UPDATE,)


class DuplicateUpdateError(RejectedError):
    """This client already contributed to the round (a different update_id)."""

    refusals = (Refusal.DUPLICATE_UPDATE,)


class UnknownClientError(RejectedError):
    """The server does not know this client (never joined, or left): join again."""

    refusals = (Refusal.UNKNOWN_CLIENT,)


class OutOfOrderError(RejectedError):
    """The call does not fit the run's state (e.g. no global model yet)."""

    refusals = (Refusal.OUT_OF_ORDER,)


class RunCompleteError(RejectedError):
    """The run is finished; download the final model."""

    refusals = (Refusal.RUN_COMPLETE,)


class AuthenticationError(RejectedError):
    """The server did not accept this robot's credential (none sent, or unknown)."""

    refusals = (Refusal.UNAUTHENTICATED,)


class PermissionDeniedError(RejectedError):
    """The credential is valid but not for this call (another robot's id, revoked, ...)."""

    refusals = (Refusal.PERMISSION_DENIED,)


class RetryLaterError(RejectedError):
    """The server cannot take the request now (a limit reached, a stalled transfer cut, its
    disk failing); the same request may succeed later: the client library retries it."""

    refusals = (Refusal.SERVER_BUSY, Refusal.TRANSFER_TIMEOUT, Refusal.STORAGE_ERROR)


REJECTIONS: dict[Refusal, type[RejectedError]] = {
    refusal: cls for cls in RejectedError.__subclasses__() for refusal in cls.refusals
}
"""The exception raised for each refusal (built from the classes; others: ``RejectedError``)."""
_RETRYABLE = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.INTERNAL,
}


_UNPRINTABLE = re.compile(r"[^\x20-\x7e]")
_DETAILS_CHARS = 2000


def _printable(text: str) -> str:
    """A server's message as the robot may log it: control and non-ASCII characters escaped
    (a hostile server cannot add lines to the robot's log), and at most 2,000 characters."""
    text = text[:_DETAILS_CHARS] + ("..." if len(text) > _DETAILS_CHARS else "")
    return _UNPRINTABLE.sub(lambda m: m.group().encode("unicode_escape").decode(), text)


def _translate(exc: grpc.aio.AioRpcError) -> FederationClientError:
    code = exc.code()
    details = _printable(exc.details() or "")
    trailing = exc.trailing_metadata() or ()
    name = next((str(v) for k, v in trailing if k == ERROR_METADATA_KEY), "")
    refusal = Refusal.from_wire(name)
    if refusal is not None and refusal.retry_later and refusal.code == code:
        return RetryLaterError(code, details, refusal)
    if code in _RETRYABLE:
        return TransportError(code, details)
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED and not name:
        return TransportError(code, details)  # gRPC's own limits (concurrent calls, ...)
    cls = REJECTIONS.get(refusal, RejectedError) if refusal is not None else RejectedError
    return cls(code, details, refusal)


@dataclass(frozen=True, kw_only=True)
class RunInfo:
    """The run's configuration, as the server announced it at join."""

    strategy: str
    synchronous: bool
    min_clients: int
    rounds: int
    round_deadline: float
    strategy_config: dict[str, float]
    max_upload_bytes: int
    chunk_bytes: int
    global_version: int
    rejoined: bool


@dataclass(frozen=True, kw_only=True)
class GlobalModel:
    version: int
    round: int
    weights: Arrays
    run_complete: bool


@dataclass(frozen=True, kw_only=True)
class NotModified:
    current_version: int
    run_complete: bool
    not_selected: bool = False
    """Asked ``only_if_selected``: ``current_version`` is newer, but its round left this
    robot out, so its weights were not sent."""


@dataclass(frozen=True, kw_only=True)
class PushResult:
    round: int
    global_version: int
    duplicate: bool
    message: str


@dataclass(frozen=True, kw_only=True)
class StatusInfo:
    global_version: int
    round: int
    state: str
    registered_clients: int
    pending_updates: int
    seconds_to_deadline: float
    rounds_total: int
    registered: bool
    reported_this_round: bool
    missed_rounds: list[int] = field(default_factory=list)
    not_selected: bool = False
    """The open round trains a sampled cohort without this robot: wait for the next version
    (always False from a server that does not sample, or predates sampling)."""
    cohort_size: int = 0
    """Robots sampled for the open round (0: no sampling)."""


_STATE_NAMES = {
    pb.ROUND_STATE_WAITING_FOR_MODEL: "waiting_for_model",
    pb.ROUND_STATE_OPEN: "open",
    pb.ROUND_STATE_COMPLETE: "complete",
}


def open_channel(
    target: str,
    credentials: ClientCredentials | None = None,
    *,
    keepalive: float = 30.0,
    reconnect_max_delay: float = 5.0,
) -> grpc.aio.Channel:
    """A channel to ``target``: TLS if ``credentials`` carry a CA, with keepalive pings; after
    an outage it tries to connect again at most ``reconnect_max_delay`` seconds apart (the
    retry policy's ``max_delay``: ``fedrl.wire.client_channel_options``)."""
    options: list[tuple[str, Any]] = [*client_channel_options(keepalive, reconnect_max_delay)]
    if credentials is None or not credentials.tls:
        return grpc.aio.insecure_channel(target, options=options)
    if credentials.tls_server_name:
        options.append(("grpc.ssl_target_name_override", credentials.tls_server_name))
    ssl = grpc.ssl_channel_credentials(
        root_certificates=credentials.tls_ca,
        private_key=credentials.tls_key,
        certificate_chain=credentials.tls_cert,
    )
    return grpc.aio.secure_channel(target, ssl, options=options)


class Transport:
    """An open channel to one server. ``timeout`` of a call: seconds it may take besides its
    long-poll (``wait``) and moving its model at ``min_transfer_rate`` bytes per second."""

    def __init__(
        self,
        target: str,
        *,
        chunk_bytes: int = 1 << 20,
        credentials: ClientCredentials | None = None,
        keepalive: float = 30.0,
        small_exchange_bytes: int = SMALL_EXCHANGE_BYTES,
        reconnect_max_delay: float = 5.0,
        min_transfer_rate: float = DEFAULT_MIN_TRANSFER_RATE,
    ) -> None:
        self.target = target
        self.chunk_bytes = chunk_bytes
        self.min_transfer_rate = min_transfer_rate
        token = credentials.token if credentials is not None else None
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None
        self._channel = open_channel(
            target, credentials, keepalive=keepalive, reconnect_max_delay=reconnect_max_delay
        )
        self._stub = pb_grpc.FederationStub(self._channel)  # type: ignore[no-untyped-call]
        # The generated stub's UploadUpdate, but data chunks go out pre-encoded
        # (fedrl.wire.encode_data_chunk): two copies of the model fewer per upload.
        self._upload = self._channel.stream_unary(
            "/fedrl.v1.Federation/UploadUpdate",
            request_serializer=serialize_chunk,
            response_deserializer=pb.UploadResponse.FromString,
            _registered_method=True,
        )
        # ... and its data chunks come back as views of the received bytes (no copies)
        self._download = self._channel.unary_stream(
            "/fedrl.v1.Federation/DownloadModel",
            request_serializer=pb.DownloadRequest.SerializeToString,
            response_deserializer=chunk_parser(pb.ModelChunk),
            _registered_method=True,
        )

        # UploadUpdate then DownloadModel in one call (a server without it says UNIMPLEMENTED)
        self._exchange = self._channel.stream_stream(
            "/fedrl.v1.Federation/Exchange",
            request_serializer=serialize_chunk,
            response_deserializer=chunk_parser(pb.ModelChunk),
            _registered_method=True,
        )
        # ... and, for a small model, in one message each way
        self._exchange_small = self._channel.unary_unary(
            "/fedrl.v1.Federation/ExchangeSmall",
            request_serializer=serialize_chunk,
            response_deserializer=chunk_list_parser(pb.ModelChunks, pb.ModelChunk),
            _registered_method=True,
        )
        self.small_exchange_bytes = small_exchange_bytes
        """Updates of up to this many tensor bytes go in ExchangeSmall (0: never); set to 0
        by itself once the server says it has no ExchangeSmall."""
        self._buffers = BufferPool()  # (a download reuses the buffer of a model let go of)

    async def close(self) -> None:
        self._buffers.clear()
        await self._channel.close()

    async def join(
        self, client_id: str, capabilities: Mapping[str, str], timeout: float
    ) -> RunInfo:
        try:
            r = await self._stub.Join(
                pb.JoinRequest(client_id=client_id, capabilities=dict(capabilities)),
                timeout=timeout,
                metadata=self._metadata,
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        c = r.config
        return RunInfo(
            strategy=c.strategy,
            synchronous=c.mode != pb.MODE_ASYNCHRONOUS,
            min_clients=c.min_clients,
            rounds=c.rounds,
            round_deadline=c.round_deadline_seconds,
            strategy_config=dict(c.strategy_config),
            max_upload_bytes=c.max_upload_bytes,
            # (a server's odd chunk size is not followed below or above what any server asks)
            chunk_bytes=min(
                max(c.chunk_bytes or self.chunk_bytes, MIN_CHUNK_BYTES), MAX_CHUNK_BYTES
            ),
            global_version=r.global_version,
            rejoined=r.rejoined,
        )

    async def download(
        self,
        client_id: str,
        after_version: int,
        wait: float,
        timeout: float,
        max_bytes: int,
        only_if_selected: bool = False,
    ) -> GlobalModel | NotModified:
        request = pb.DownloadRequest(
            client_id=client_id,
            after_version=after_version,
            wait_seconds=wait,
            only_if_selected=only_if_selected,
        )
        call = self._download(request, metadata=self._metadata)
        try:
            async with asyncio.timeout(wait + timeout) as deadline:
                grow = self._grow(deadline, timeout)
                return await _read_model(aiter(call), call.cancel, max_bytes, self._buffers, grow)
        except TimeoutError as exc:
            call.cancel()
            raise TransportError(
                grpc.StatusCode.DEADLINE_EXCEEDED, "the download was not done in time"
            ) from exc
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc

    async def upload(
        self,
        *,
        client_id: str,
        update_id: str,
        weights: Mapping[str, npt.NDArray[np.generic]],
        base_version: int,
        num_samples: int,
        metrics: Mapping[str, float],
        initial: bool,
        timeout: float,
    ) -> PushResult:
        meta, views = prepare(weights)
        header = _update_header(
            client_id, update_id, meta, base_version, num_samples, metrics, initial
        )
        timeout += transfer_seconds(meta.total_bytes, self.min_transfer_rate)
        try:
            r = await self._upload(
                self._update_messages(header, views), timeout=timeout, metadata=self._metadata
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        return _push_result(r)

    async def exchange(
        self,
        *,
        client_id: str,
        update_id: str,
        weights: Mapping[str, npt.NDArray[np.generic]],
        base_version: int,
        num_samples: int,
        metrics: Mapping[str, float],
        after_version: int,
        wait: float,
        only_if_selected: bool,
        timeout: float,
        max_bytes: int,
    ) -> tuple[PushResult, GlobalModel | NotModified | None] | None:
        """Upload a trained update and download what follows ``after_version`` in one call
        (ExchangeSmall for an update of up to ``small_exchange_bytes``, else Exchange).

        None: the server has no Exchange (an older server; it took nothing in). Errors
        before the acknowledgement are the upload's; once the update is acknowledged, a
        failure of the download half gives ``(result, None)`` (the update stands; download
        as usual). (grpc.aio may report a server's early refusal, UNIMPLEMENTED included, as
        INTERNAL when a request write loses the race with it, grpc/grpc#36066: that comes as
        a retryable TransportError.)
        """
        meta, views = prepare(weights)
        header = _update_header(client_id, update_id, meta, base_version, num_samples, metrics)
        header.next.CopyFrom(
            pb.DownloadRequest(
                client_id=client_id,
                after_version=after_version,
                wait_seconds=wait,
                only_if_selected=only_if_selected,
            )
        )
        sending = transfer_seconds(meta.total_bytes, self.min_transfer_rate)
        if meta.total_bytes <= self.small_exchange_bytes:
            head = pb.UpdateChunk(header=header).SerializeToString()
            if len(head) <= _SMALL_HEADER_BYTES:
                # (one deadline for both ways: the model coming back is the update's size)
                answer = await self._small(head, views, wait + timeout + 2 * sending, max_bytes)
                if answer is not None:
                    return answer
                log.info("the server at %s has no ExchangeSmall: using Exchange", self.target)
                self.small_exchange_bytes = 0
        call = self._exchange(self._update_messages(header, views), metadata=self._metadata)
        chunks = aiter(call)
        result: PushResult | None = None
        try:
            async with asyncio.timeout(timeout + sending) as deadline:
                result = await _acknowledged(call, chunks)
                if result is None:
                    return None
                deadline.reschedule(asyncio.get_running_loop().time() + wait + timeout)
                grow = self._grow(deadline, timeout)
                try:
                    return result, await _read_model(
                        chunks, call.cancel, max_bytes, self._buffers, grow
                    )
                except grpc.aio.AioRpcError as exc:
                    failure = exc.code().name
                except FederationClientError as exc:
                    failure = str(exc)
        except TimeoutError as exc:
            call.cancel()
            if result is None:
                raise TransportError(
                    grpc.StatusCode.DEADLINE_EXCEEDED, "Exchange: the upload was not done in time"
                ) from exc
            failure = "not done in time"
        log.info("exchange: the update stands; its download failed (%s)", failure)
        return result, None

    def _grow(self, deadline: asyncio.Timeout, timeout: float) -> Callable[[int], None]:
        """What a download does when its header tells the model's size: its deadline becomes
        ``timeout`` plus the model's transfer time, from now."""
        loop = asyncio.get_running_loop()

        def grow(nbytes: int) -> None:
            moving = transfer_seconds(nbytes, self.min_transfer_rate)
            deadline.reschedule(loop.time() + timeout + moving)

        return grow

    async def _small(
        self, head: bytes, views: list[memoryview], timeout: float, max_bytes: int
    ) -> tuple[PushResult, GlobalModel | NotModified | None] | None:
        """:meth:`exchange` through ExchangeSmall; None if the server does not have it."""
        request = b"".join(
            chunk_list_parts(
                [[head], *(data_chunk_parts(p) for p in iter_chunk_parts(views, self.chunk_bytes))]
            )
        )
        try:
            chunks = await self._exchange_small(request, timeout=timeout, metadata=self._metadata)
        except grpc.aio.AioRpcError as exc:
            if exc.code() == grpc.StatusCode.UNIMPLEMENTED:
                return None
            raise _translate(exc) from exc
        first = chunks[0] if chunks else None
        if not isinstance(first, pb.ModelChunk) or first.WhichOneof("kind") != "uploaded":
            raise TransportError(
                grpc.StatusCode.DATA_LOSS, "ExchangeSmall answered without acknowledging the upload"
            )
        result = _push_result(first.uploaded)
        if len(chunks) == 1:  # (the server left the model to a download)
            return result, None
        try:
            return result, await _read_model(
                _replay(chunks[1:]), _nothing, max_bytes, self._buffers
            )
        except FederationClientError as exc:
            log.info("exchange: the update stands; its download failed (%s)", exc)
        return result, None

    def _update_messages(
        self, header: pb.UpdateHeader, views: list[memoryview]
    ) -> AsyncIterator[pb.UpdateChunk | bytes]:
        chunk_bytes = self.chunk_bytes

        async def messages() -> AsyncIterator[pb.UpdateChunk | bytes]:
            yield pb.UpdateChunk(header=header)
            for parts in iter_chunk_parts(views, chunk_bytes):
                yield encode_data_chunk(parts)  # a pre-encoded UpdateChunk

        return messages()

    async def status(self, client_id: str, timeout: float) -> StatusInfo:
        try:
            r = await self._stub.GetStatus(
                pb.StatusRequest(client_id=client_id), timeout=timeout, metadata=self._metadata
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        return StatusInfo(
            global_version=r.global_version,
            round=r.round,
            state=_STATE_NAMES.get(r.state, "unknown"),
            registered_clients=r.registered_clients,
            pending_updates=r.pending_updates,
            seconds_to_deadline=r.seconds_to_deadline,
            rounds_total=r.rounds_total,
            registered=r.registered,
            reported_this_round=r.reported_this_round,
            missed_rounds=list(r.missed_rounds),
            not_selected=r.not_selected,
            cohort_size=r.cohort_size,
        )

    async def leave(self, client_id: str, reason: str, timeout: float) -> None:
        try:
            await self._stub.Leave(
                pb.LeaveRequest(client_id=client_id, reason=reason),
                timeout=timeout,
                metadata=self._metadata,
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc


async def _replay(items: list[T]) -> AsyncIterator[T]:
    for item in items:
        yield item


def _nothing() -> None:
    """(No call to cancel: ExchangeSmall's answer has arrived whole.)"""


async def _acknowledged(
    call: grpc.aio.StreamStreamCall[Any, Any], chunks: AsyncIterator[pb.ModelChunk | memoryview]
) -> PushResult | None:
    """Exchange's first answer: the upload's acknowledgement (None: no Exchange there)."""
    try:
        first = await anext(chunks, None)
    except grpc.aio.AioRpcError as exc:
        if exc.code() == grpc.StatusCode.UNIMPLEMENTED:
            return None
        raise _translate(exc) from exc
    if not isinstance(first, pb.ModelChunk) or first.WhichOneof("kind") != "uploaded":
        call.cancel()
        raise TransportError(
            grpc.StatusCode.DATA_LOSS, "Exchange answered without acknowledging the upload"
        )
    return _push_result(first.uploaded)


async def _read_model(
    chunks: AsyncIterator[pb.ModelChunk | memoryview],
    cancel: Callable[[], object],
    max_bytes: int,
    buffers: BufferPool | None = None,
    grow: Callable[[int], None] | None = None,
) -> GlobalModel | NotModified:
    """The answer of a DownloadModel (or of Exchange after its ``uploaded``): a model
    assembled from its header and data chunks, or NotModified. ``grow`` is told the model's
    size once its header has come (the call's deadline grows with it)."""
    try:
        header: pb.ModelHeader | None = None
        assembler: Assembler | None = None
        async for chunk in chunks:
            if isinstance(chunk, memoryview):
                if assembler is None:
                    raise PayloadError("data arrived before the model's header")
                assembler.feed(chunk)
                continue
            kind = chunk.WhichOneof("kind")
            if kind == "not_modified":
                nm = chunk.not_modified
                return NotModified(
                    current_version=nm.current_version,
                    run_complete=nm.run_complete,
                    not_selected=nm.not_selected,
                )
            if kind == "header":
                header = chunk.header
                meta = meta_from_pb(header.payload)
                if meta.total_bytes > max_bytes:
                    cancel()
                    raise InvalidRequestError(
                        grpc.StatusCode.RESOURCE_EXHAUSTED,
                        f"the server offers a model of {meta.total_bytes} bytes, more than "
                        f"this robot accepts ({max_bytes}); refused",
                    )
                if grow is not None:
                    grow(meta.total_bytes)
                assembler = Assembler(meta, max_bytes=max_bytes, pool=buffers)
            elif kind == "data" and assembler is not None:
                assembler.feed(chunk.data)
            else:
                raise PayloadError(f"unexpected {kind or 'empty'} message in a model download")
        if header is None or assembler is None:
            raise TransportError(grpc.StatusCode.DATA_LOSS, "download ended without a model")
        weights = assembler.finish()
    except PayloadError as exc:
        raise TransportError(grpc.StatusCode.DATA_LOSS, f"download corrupted: {exc}") from exc
    return GlobalModel(
        version=header.version,
        round=header.round,
        weights=weights,
        run_complete=header.run_complete,
    )


def _update_header(
    client_id: str,
    update_id: str,
    meta: PayloadMeta,
    base_version: int,
    num_samples: int,
    metrics: Mapping[str, float],
    initial: bool = False,
) -> pb.UpdateHeader:
    return pb.UpdateHeader(
        client_id=client_id,
        update_id=update_id,
        kind=pb.UPDATE_KIND_INITIAL if initial else pb.UPDATE_KIND_TRAINED,
        base_version=base_version,
        num_samples=num_samples,
        metrics={k: float(v) for k, v in metrics.items()},
        payload=meta_to_pb(meta),
    )


def _push_result(r: pb.UploadResponse) -> PushResult:
    return PushResult(
        round=r.round, global_version=r.global_version, duplicate=r.duplicate, message=r.message
    )
