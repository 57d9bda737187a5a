"""The client side of the wire, for a site server talking to its upstream server.

A site server is a robot of its upstream (``fedserver.upstream``), so it speaks the robots'
half of ``fedrl.v1.Federation``: Join, DownloadModel, UploadUpdate, GetStatus. This module is
that half for the server package (which may not import ``fedclient``: the layering rule), and
besides ``fedserver.transport`` the only server module that imports the generated code. It
does what ``fedclient.transport`` does, with the payload encoding shared through
``fedrl.codec`` and ``fedrl.wire``: one call per method, no retries (the caller owns them).

A failed call raises ``UplinkError``: ``retryable`` for a transport failure (upstream down,
connection lost, deadline) or a refusal the upstream marks "retry later" (busy, storage);
otherwise ``refusal`` names the upstream's reason (``fedrl.errors.Refusal``).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any

import grpc
import numpy.typing as npt

from fedrl.codec import (
    DEFAULT_MIN_TRANSFER_RATE,
    Assembler,
    PayloadError,
    iter_chunk_parts,
    prepare,
    transfer_seconds,
)
from fedrl.errors import Refusal
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import (
    ERROR_METADATA_KEY,
    chunk_parser,
    client_channel_options,
    encode_data_chunk,
    meta_from_pb,
    meta_to_pb,
    serialize_chunk,
)

Arrays = dict[str, npt.NDArray[Any]]

_RETRYABLE = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.INTERNAL,
}


class UplinkError(Exception):
    """A call to the upstream failed; ``retryable``: the same call may succeed later."""

    def __init__(
        self, code: grpc.StatusCode, message: str, refusal: Refusal | None, retryable: bool
    ) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.refusal = refusal
        self.retryable = retryable


def _translate(exc: grpc.aio.AioRpcError) -> UplinkError:
    code = exc.code()
    name = next((str(v) for k, v in exc.trailing_metadata() or () if k == ERROR_METADATA_KEY), "")
    refusal = Refusal.from_wire(name)
    retryable = (
        (refusal is not None and refusal.retry_later)
        or (refusal is None and code in _RETRYABLE)
        or (not name and code == grpc.StatusCode.RESOURCE_EXHAUSTED)  # gRPC's own limits
    )
    return UplinkError(code, exc.details() or "", refusal, retryable)


@dataclass(frozen=True, kw_only=True)
class UpstreamRun:
    """What the upstream announced at join."""

    rounds: int
    synchronous: bool
    strategy: str
    chunk_bytes: int
    global_version: int
    max_num_samples: int | None = None
    """The most ``num_samples`` one update may claim there; None: not announced (an
    upstream from before ``RunConfig.max_num_samples``)."""


@dataclass(frozen=True, kw_only=True)
class UpstreamModel:
    version: int
    weights: Arrays
    run_complete: bool


@dataclass(frozen=True, kw_only=True)
class UpstreamStatus:
    global_version: int
    complete: bool
    registered: bool
    reported_this_round: bool
    not_selected: bool = False
    """A sampling upstream's open round leaves this site out (it should not train it)."""
    seconds_to_deadline: float = math.inf
    """Until the upstream's round deadline (negative once past; inf: no rounds, asynchronous)."""


@dataclass(frozen=True, kw_only=True, repr=False)
class UplinkCredentials:
    """TLS material (PEM bytes) and a token, read from the ``UpstreamConfig`` files."""

    tls_ca: bytes | None = None
    tls_cert: bytes | None = None
    tls_key: bytes | None = None
    tls_server_name: str = ""
    token: str | None = None

    def __repr__(self) -> str:  # never print the key or the token
        return f"UplinkCredentials(tls={self.tls_ca is not None}, token={bool(self.token)})"


class Uplink:
    """An open channel to the upstream server, acting as ``client_id`` (empty: the id the
    credential names); after an outage it tries to connect again at most ``retry_max_delay``
    seconds apart (``fedrl.wire.reconnect_options``), as often as its caller retries.

    A call that moves a model may take its ``timeout`` plus the time the model's bytes take
    at ``min_transfer_rate`` bytes per second (``fedrl.codec.transfer_seconds``): a whole
    model over a slow link is not cut off at a fixed deadline, attempt after attempt."""

    def __init__(
        self,
        target: str,
        client_id: str,
        credentials: UplinkCredentials,
        *,
        retry_max_delay: float,
        min_transfer_rate: float = DEFAULT_MIN_TRANSFER_RATE,
    ) -> None:
        self.target = target
        self.client_id = client_id
        self.min_transfer_rate = min_transfer_rate
        self.chunk_bytes = 1 << 20
        token = credentials.token
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None
        options: list[tuple[str, Any]] = [*client_channel_options(30.0, retry_max_delay)]
        if credentials.tls_ca is None:
            self._channel = grpc.aio.insecure_channel(target, options=options)
        else:
            if credentials.tls_server_name:
                options.append(("grpc.ssl_target_name_override", credentials.tls_server_name))
            ssl = grpc.ssl_channel_credentials(
                root_certificates=credentials.tls_ca,
                private_key=credentials.tls_key,
                certificate_chain=credentials.tls_cert,
            )
            self._channel = grpc.aio.secure_channel(target, ssl, options=options)
        self._stub = pb_grpc.FederationStub(self._channel)  # type: ignore[no-untyped-call]
        self._upload = self._channel.stream_unary(
            "/fedrl.v1.Federation/UploadUpdate",
            request_serializer=serialize_chunk,
            response_deserializer=pb.UploadResponse.FromString,
            _registered_method=True,
        )
        self._download = self._channel.unary_stream(
            "/fedrl.v1.Federation/DownloadModel",
            request_serializer=pb.DownloadRequest.SerializeToString,
            response_deserializer=chunk_parser(pb.ModelChunk),
            _registered_method=True,
        )

    async def close(self) -> None:
        await self._channel.close()

    async def join(self, capabilities: Mapping[str, str], timeout: float) -> UpstreamRun:
        try:
            r = await self._stub.Join(
                pb.JoinRequest(client_id=self.client_id, capabilities=dict(capabilities)),
                timeout=timeout,
                metadata=self._metadata,
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        self.chunk_bytes = r.config.chunk_bytes or self.chunk_bytes
        return UpstreamRun(
            rounds=r.config.rounds,
            synchronous=r.config.mode != pb.MODE_ASYNCHRONOUS,
            strategy=r.config.strategy,
            chunk_bytes=self.chunk_bytes,
            global_version=r.global_version,
            max_num_samples=r.config.max_num_samples or None,
        )

    async def download(
        self, after_version: int, wait: float, timeout: float, max_bytes: int
    ) -> UpstreamModel | int:
        """The upstream's model if a version newer than ``after_version`` appears within
        ``wait`` seconds (or the run is complete); otherwise its current version. The call
        may take ``wait + timeout`` seconds to the model's header, then ``timeout`` plus the
        model's transfer time (its size is known only then, so the deadline is this
        method's, not gRPC's)."""
        request = pb.DownloadRequest(
            client_id=self.client_id, after_version=after_version, wait_seconds=wait
        )
        header: pb.ModelHeader | None = None
        assembler: Assembler | None = None
        loop = asyncio.get_running_loop()
        call = self._download(request, metadata=self._metadata)
        try:
            async with asyncio.timeout(wait + timeout) as deadline:
                async for chunk in call:
                    if isinstance(chunk, memoryview):
                        if assembler is None:
                            raise PayloadError("data arrived before the model's header")
                        assembler.feed(chunk)
                        continue
                    kind = chunk.WhichOneof("kind")
                    if kind == "not_modified":
                        return int(chunk.not_modified.current_version)
                    if kind == "header":
                        header = chunk.header
                        meta = meta_from_pb(header.payload)
                        moving = transfer_seconds(meta.total_bytes, self.min_transfer_rate)
                        deadline.reschedule(loop.time() + timeout + moving)
                        assembler = Assembler(meta, max_bytes=max_bytes)
                    elif assembler is not None:
                        assembler.feed(chunk.data)
            if header is None or assembler is None:
                raise PayloadError("the download ended without a model")
            weights = assembler.finish()
        except TimeoutError as exc:
            call.cancel()
            raise UplinkError(
                grpc.StatusCode.DEADLINE_EXCEEDED,
                "download not complete in time"
                + ("" if header is None else f" ({header.payload.total_bytes} bytes)"),
                None,
                True,
            ) from exc
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        except PayloadError as exc:  # damaged in transit: try again
            raise UplinkError(grpc.StatusCode.DATA_LOSS, str(exc), None, True) from exc
        return UpstreamModel(
            version=header.version, weights=weights, run_complete=header.run_complete
        )

    async def upload(
        self,
        *,
        update_id: str,
        weights: Mapping[str, npt.NDArray[Any]],
        base_version: int,
        num_samples: int,
        metrics: Mapping[str, float],
        timeout: float,
    ) -> bool:
        """Send one trained update; returns whether the upstream had it already (a resend).
        The call may take ``timeout`` plus the update's transfer time."""
        meta, views = prepare(weights)
        timeout += transfer_seconds(meta.total_bytes, self.min_transfer_rate)
        header = pb.UpdateHeader(
            client_id=self.client_id,
            update_id=update_id,
            kind=pb.UPDATE_KIND_TRAINED,
            base_version=base_version,
            num_samples=num_samples,
            metrics=dict(metrics),
            payload=meta_to_pb(meta),
        )

        async def messages() -> AsyncIterator[pb.UpdateChunk | bytes]:
            yield pb.UpdateChunk(header=header)
            for parts in iter_chunk_parts(views, self.chunk_bytes):
                yield encode_data_chunk(parts)

        try:
            r = await self._upload(messages(), timeout=timeout, metadata=self._metadata)
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        return bool(r.duplicate)

    async def status(self, timeout: float) -> UpstreamStatus:
        try:
            r = await self._stub.GetStatus(
                pb.StatusRequest(client_id=self.client_id), timeout=timeout, metadata=self._metadata
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
        return UpstreamStatus(
            global_version=r.global_version,
            complete=r.state == pb.ROUND_STATE_COMPLETE,
            registered=r.registered,
            reported_this_round=r.reported_this_round,
            not_selected=r.not_selected,
            seconds_to_deadline=r.seconds_to_deadline,
        )

    async def leave(self, reason: str, timeout: float) -> None:
        try:
            await self._stub.Leave(
                pb.LeaveRequest(client_id=self.client_id, reason=reason),
                timeout=timeout,
                metadata=self._metadata,
            )
        except grpc.aio.AioRpcError as exc:
            raise _translate(exc) from exc
