"""Conversions between ``fedrl.codec`` descriptions and their protobuf messages.

Shared by both transports (``fedserver.transport`` and ``fedclient.transport``) so the payload
description is encoded in exactly one place.
"""

from __future__ import annotations

from fedrl.codec import PayloadMeta, TensorMeta
from fedrl.v1 import federation_pb2 as pb

ERROR_METADATA_KEY = "fedrl-error"
"""Trailing-metadata key naming the server's domain error class on a refused call."""


def meta_to_pb(meta: PayloadMeta) -> pb.Payload:
    return pb.Payload(
        tensors=[pb.TensorSpec(name=t.name, dtype=t.dtype, shape=t.shape) for t in meta.tensors],
        total_bytes=meta.total_bytes,
        checksum=meta.checksum,
        checksum_algorithm=meta.algorithm,
    )


def meta_from_pb(payload: pb.Payload) -> PayloadMeta:
    return PayloadMeta(
        tensors=tuple(TensorMeta(t.name, t.dtype, tuple(t.shape)) for t in payload.tensors),
        total_bytes=payload.total_bytes,
        checksum=payload.checksum,
        algorithm=payload.checksum_algorithm,
    )
