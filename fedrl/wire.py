"""Conversions between ``fedrl.codec`` descriptions and their protobuf messages.

Shared by both transports (``fedserver.transport`` and ``fedclient.transport``) so the payload
description is encoded in exactly one place; and the channel options of the two client
sides (a robot's ``fedclient.transport``, a site's ``fedserver.uplink``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any, TypeVar, cast

from google.protobuf.message import Message

from fedrl.codec import (
    MAX_TENSORS,
    MIN_CHUNK_BYTES,
    PayloadError,
    PayloadMeta,
    TensorMeta,
)
from fedrl.v1 import federation_pb2 as pb

ERROR_METADATA_KEY = "fedrl-error"
"""Trailing-metadata key naming the refusal (``fedrl.errors.Refusal.wire_name``) of a refused
call."""
MAX_MESSAGE_BYTES = 16 << 20
"""gRPC message size limit of both sides: chunks are ~1 MiB; this leaves room for headers."""


def client_channel_options(keepalive: float, reconnect_max_delay: float) -> list[tuple[str, int]]:
    """The options of a channel to a federation server, a robot's or a site's to its
    upstream: a connection of its own (robots simulated in one process do not share a
    socket), this package's message limit, keepalive pings every ``keepalive`` seconds while
    a call is open (a half-open link fails the call instead of waiting out its deadline; the
    server allows one every ``[limits] min_ping_interval``), and :func:`reconnect_options`."""
    return [
        ("grpc.use_local_subchannel_pool", 1),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.keepalive_time_ms", int(keepalive * 1000)),
        ("grpc.keepalive_timeout_ms", int(min(keepalive, 10.0) * 1000)),
        ("grpc.keepalive_permit_without_calls", 0),
        ("grpc.http2.max_pings_without_data", 0),
        *reconnect_options(reconnect_max_delay),
    ]


def reconnect_options(max_delay: float) -> list[tuple[str, int]]:
    """Channel options that keep gRPC's own reconnect backoff within ``max_delay`` seconds.

    A channel whose connection attempts fail waits 1 s, then 1.6 times longer after each
    failure, up to 120 s; until that wait is over every call fails at once (UNAVAILABLE)
    without trying the network, so a caller retrying every ``max_delay`` seconds would find a
    server that came back only up to two minutes later. (``grpc.min_reconnect_backoff_ms`` is
    left alone: despite its name it is the time one connection attempt may take, 20 s, which
    a slow link's TLS handshake needs.)"""
    longest = max(1, int(max_delay * 1000))
    return [
        ("grpc.initial_reconnect_backoff_ms", min(1000, longest)),
        ("grpc.max_reconnect_backoff_ms", longest),
    ]


_REMEMBERED = 16
"""Model descriptions each direction's conversion remembers: a fleet moves the same model's
description with every transfer, and building it field by field in Python cost more than
the rest of a small model's header (~50 us for the paper's 14 tensors, against ~3 us)."""
_TO_PB: dict[tuple[TensorMeta, ...], pb.Payload] = {}
_FROM_PB: dict[bytes, tuple[TensorMeta, ...]] = {}
_REMEMBER_BYTES = 64 << 10
"""Descriptions larger than this (a model of thousands of tensors) are not remembered."""


_REMEMBERING = threading.Lock()


def _remember(cache: dict[Any, Any], key: Any, value: Any) -> None:
    with _REMEMBERING:  # (the server converts in its worker threads too)
        while len(cache) >= _REMEMBERED:
            del cache[next(iter(cache))]  # (the oldest)
        cache[key] = value


def meta_to_pb(meta: PayloadMeta) -> pb.Payload:
    tensors = _TO_PB.get(meta.tensors)
    if tensors is None:
        tensors = pb.Payload(
            tensors=[pb.TensorSpec(name=t.name, dtype=t.dtype, shape=t.shape) for t in meta.tensors]
        )
        if tensors.ByteSize() <= _REMEMBER_BYTES:
            _remember(_TO_PB, meta.tensors, tensors)
    payload = pb.Payload()
    payload.MergeFrom(tensors)  # (a copy in C: the remembered message is never handed out)
    payload.total_bytes = meta.total_bytes
    payload.checksum = meta.checksum
    payload.checksum_algorithm = meta.algorithm
    return payload


def meta_from_pb(payload: pb.Payload) -> PayloadMeta:
    """The description in ``payload``; ``PayloadError`` past :data:`MAX_TENSORS` tensors (the
    rest is checked by ``fedrl.codec.validate_meta``)."""
    if len(payload.tensors) > MAX_TENSORS:
        raise PayloadError(
            f"the payload describes {len(payload.tensors)} tensors; at most {MAX_TENSORS} "
            "are accepted"
        )
    probe = pb.Payload()
    probe.CopyFrom(payload)
    probe.checksum = b""  # the key: everything but what differs between two transfers
    key = probe.SerializeToString()
    tensors = _FROM_PB.get(key)
    if tensors is None:
        tensors = tuple(TensorMeta(t.name, t.dtype, tuple(t.shape)) for t in payload.tensors)
        if len(key) <= _REMEMBER_BYTES:
            _remember(_FROM_PB, key, tensors)
    return PayloadMeta(
        tensors=tensors,
        total_bytes=payload.total_bytes,
        checksum=payload.checksum,
        algorithm=payload.checksum_algorithm,
    )


DATA_FIELD_NUMBER = 2
"""``data`` is field 2 of both ``ModelChunk`` and ``UpdateChunk`` (a test holds the proto to it)."""
_DATA_TAG = bytes([DATA_FIELD_NUMBER << 3 | 2])  # wire type 2: length-delimited


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if not value:
            out.append(low)
            return bytes(out)
        out.append(low | 0x80)


def data_chunk_parts(parts: Sequence[memoryview | bytes]) -> list[memoryview | bytes]:
    """:func:`encode_data_chunk`'s bytes as a list of pieces, not yet joined."""
    size = sum(memoryview(p).nbytes for p in parts)
    return [_DATA_TAG, _varint(size), *parts]


def encode_data_chunk(parts: Sequence[memoryview | bytes]) -> bytes:
    """The wire bytes of a ``ModelChunk`` / ``UpdateChunk`` whose ``data`` is the
    concatenation of ``parts``: exactly what ``SerializeToString`` gives, with one copy of the
    payload instead of three (slice to bytes, message construction, serialization), which was
    most of the CPU time of a large transfer."""
    return b"".join(data_chunk_parts(parts))


SMALL_EXCHANGE_BYTES = 1 << 20
"""Largest model (tensor bytes) that ``ExchangeSmall`` carries in one message: a robot sends
updates up to this size through it, and the server puts a version up to this size in the
answer (a larger one is left to a download). Both sides' message limits leave room for it
and a header."""
MAX_SMALL_CHUNKS = 3 + -(-SMALL_EXCHANGE_BYTES // MIN_CHUNK_BYTES)
"""Most chunks an ``ExchangeSmall`` message may hold: a header (the answer: the upload's
acknowledgement and the model's header) and the data of a small model in chunks of at least
``MIN_CHUNK_BYTES``. :func:`chunk_list_parser` refuses more before building any of them."""
CHUNKS_FIELD_NUMBER = 1
"""``chunks`` is field 1 of both ``UpdateChunks`` and ``ModelChunks`` (a test holds the proto
to it)."""
_CHUNKS_TAG = bytes([CHUNKS_FIELD_NUMBER << 3 | 2])


def chunk_list_parts(chunks: Sequence[Sequence[memoryview | bytes]]) -> list[memoryview | bytes]:
    """The wire bytes, as pieces, of an ``UpdateChunks`` / ``ModelChunks`` whose chunks are
    the serialized chunk messages given, each as the list of its pieces (so a chunk's data
    is copied once, when the pieces are joined)."""
    out: list[memoryview | bytes] = []
    for pieces in chunks:
        size = sum(memoryview(p).nbytes for p in pieces)
        out += (_CHUNKS_TAG, _varint(size), *pieces)
    return out


M = TypeVar("M", bound=Message)


def _read_varint(data: memoryview, offset: int) -> tuple[int, int]:
    """The varint at ``offset`` and the offset after it (-1, -1 if it does not end in time)."""
    value = shift = 0
    for i in range(offset, min(offset + 10, len(data))):
        byte = data[i]
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, i + 1
        shift += 7
    return -1, -1


def chunk_parser(message: type[M]) -> Callable[[bytes], M | memoryview]:
    """Deserializer for a chunk stream of ``message`` (``ModelChunk`` or ``UpdateChunk``):
    a message made of its ``data`` field alone comes back as a memoryview of that field's
    bytes inside the received buffer (no copy; the parsed message's ``data`` would be a copy,
    made again on each access), anything else as the parsed message."""

    def parse(raw: bytes) -> M | memoryview:
        return _parse_chunk(message, memoryview(raw), raw)

    return parse


def _parse_chunk(message: type[M], view: memoryview, raw: bytes | None = None) -> M | memoryview:
    """``view`` (all of ``raw`` if given) as :func:`chunk_parser` describes."""
    if view[:1] == _DATA_TAG:
        size, start = _read_varint(view, 1)
        if start > 0 and start + size == len(view):
            return view[start:]
    return message.FromString(raw if raw is not None else view.tobytes())  # (headers: small)


def chunk_list_parser(
    container: type[Message], message: type[M], max_chunks: int = MAX_SMALL_CHUNKS
) -> Callable[[bytes], list[M | memoryview]]:
    """Deserializer for ``ExchangeSmall``'s ``UpdateChunks`` / ``ModelChunks``: the chunks, each
    as :func:`chunk_parser` gives it (a data chunk as a view of the received bytes). A message
    with anything but its chunks in it is parsed by protobuf instead.

    A message of more than ``max_chunks`` chunks raises ``ValueError`` before they are built:
    gRPC runs a request's deserializer before any handler, so before the caller is
    authenticated, and 2 MiB of empty chunks made a million Python objects (seconds of the
    event loop, ~900 MiB)."""

    def parse(raw: bytes) -> list[M | memoryview]:
        view = memoryview(raw)
        chunks: list[M | memoryview] = []
        at, end = 0, len(view)
        while at < end:
            size, start = (-1, -1) if view[at] != _CHUNKS_TAG[0] else _read_varint(view, at + 1)
            if start < 0 or start + size > end:
                parsed = cast(Any, container.FromString(raw)).chunks
                if len(parsed) > max_chunks:
                    raise _too_many(len(parsed), max_chunks)
                return list(parsed)
            if len(chunks) == max_chunks:
                raise _too_many(len(chunks) + 1, max_chunks)
            chunks.append(_parse_chunk(message, view[start : start + size]))
            at = start + size
        return chunks

    return parse


def _too_many(count: int, limit: int) -> ValueError:
    return ValueError(f"a message of {count} chunks or more; at most {limit} are accepted")


def serialize_chunk(message: Message | bytes) -> bytes:
    """Serializer for the chunk streams: bytes from :func:`encode_data_chunk` go out as they
    are; messages (headers, NotModified) are serialized as usual."""
    if isinstance(message, bytes):
        return message
    return message.SerializeToString()
