"""Named numpy arrays <-> the chunked byte payload of a model transfer.

A payload is the raw bytes of each tensor (C order, explicit little-endian dtype), concatenated
in a fixed tensor order, described by a ``PayloadMeta`` (names, dtypes, shapes, total size and
XXH3-128 checksum). The sender cuts it into chunks of at most ``chunk_bytes``; the receiver
copies chunks into one preallocated buffer and checks size and checksum before any array is
handed out.
No pickle anywhere: only numeric dtypes are allowed, so nothing executable can travel.

This module knows nothing about protobuf; each side's transport maps ``PayloadMeta`` to and from
the wire messages.
"""

from __future__ import annotations

import functools
import math
import sys
import sysconfig
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import xxhash

DEFAULT_CHUNK_BYTES = 1 << 20
DEFAULT_MIN_TRANSFER_RATE = 1_000_000.0
"""Bytes per second a client's model transfer is given at least (``transfer_seconds``)."""
CHECKSUM_ALGORITHM = "xxh3-128"
_DIGEST_BYTES = 16
_ALLOWED_KINDS = frozenset("fiub")  # float, signed, unsigned, bool
_MAX_NDIM = 32
_MAX_TENSOR_BYTES = 1 << 62

NDArray = npt.NDArray[np.generic]


class PayloadError(ValueError):
    """A payload or its description is malformed, truncated, oversized or corrupted."""


class TensorMeta(NamedTuple):
    """Name, dtype string (e.g. ``"<f4"``) and shape of one tensor. (A tuple, so that a
    model's description is hashed and compared in C: the caches of descriptions do both for
    every transfer.)"""

    name: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True, slots=True)
class PayloadMeta:
    """Everything a receiver needs to check and decode a payload."""

    tensors: tuple[TensorMeta, ...]
    total_bytes: int
    checksum: bytes
    algorithm: str = CHECKSUM_ALGORITHM

    def signature(self) -> tuple[tuple[str, str, tuple[int, ...]], ...]:
        """The (name, dtype, shape) list, for comparing two models' layouts."""
        return self.tensors


def _wire_array(name: str, array: NDArray) -> NDArray:
    """The C-contiguous little-endian form of ``array`` (a copy only when needed)."""
    if not isinstance(array, np.ndarray):
        raise PayloadError(f"tensor {name!r}: expected a numpy array, got {type(array).__name__}")
    if array.dtype.kind not in _ALLOWED_KINDS:
        raise PayloadError(f"tensor {name!r}: dtype {array.dtype} is not numeric")
    dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
    return np.ascontiguousarray(array, dtype=dtype)


def _as_bytes(array: NDArray) -> memoryview:
    """The bytes of a C-contiguous array (a quarter of the cost of a uint8 view's ``.data``,
    which memoryview cannot give for an empty array)."""
    if array.size == 0:
        return memoryview(b"")
    return array.data.cast("B")


def prepare(arrays: Mapping[str, NDArray]) -> tuple[PayloadMeta, list[memoryview]]:
    """Describe ``arrays`` (in mapping order) and return their byte views for sending."""
    if not arrays:
        raise PayloadError("a model needs at least one tensor")
    layout: list[tuple[str, str, tuple[int, ...]]] = []
    views: list[memoryview] = []
    digest = xxhash.xxh3_128()
    for name, raw in arrays.items():
        array = _wire_array(name, raw)
        layout.append((name, array.dtype.str, array.shape))
        view = _as_bytes(array)
        digest.update(view)
        views.append(view)
    total = sum(v.nbytes for v in views)
    return PayloadMeta(_described(tuple(layout)), total, digest.digest()), views


@functools.lru_cache(maxsize=16)
def _described(layout: tuple[tuple[str, str, tuple[int, ...]], ...]) -> tuple[TensorMeta, ...]:
    """The TensorMeta of each (name, dtype, shape), remembered for the last layouts: a robot
    sends the same model's every round, and the same tuple each time lets later caches
    (``fedrl.wire.meta_to_pb``) find it by identity."""
    return tuple(TensorMeta(n, dtype, tuple(int(d) for d in shape)) for n, dtype, shape in layout)


MIN_CHUNK_BYTES = 64 << 10
MAX_CHUNK_BYTES = 8 << 20
"""The data chunk sizes a server may ask for (``chunk_bytes``) and a robot uses: smaller chunks
only add per-message cost, and they would let one ``ExchangeSmall`` message hold thousands."""
MAX_TENSORS = 16384
"""Most tensors a payload may describe. A header is parsed into one Python object per tensor
before anything else can be checked, so a 2 MiB header of empty tensors would otherwise cost
seconds of the receiver's event loop and hundreds of MiB (real models have hundreds)."""
MAX_NAME_CHARS = 512
"""Longest tensor name accepted (PyTorch's are well under 100)."""


def iter_chunk_parts(
    views: list[memoryview], chunk_bytes: int = DEFAULT_CHUNK_BYTES
) -> Iterator[list[memoryview]]:
    """Cut the concatenation of ``views`` into chunks of at most ``chunk_bytes``, each given as
    the list of view slices it is made of (nothing is copied).

    Small tensors are coalesced so a model of many tiny layers still moves in few messages.
    """
    if chunk_bytes <= 0:
        raise ValueError(f"chunk_bytes must be positive, got {chunk_bytes}")
    parts: list[memoryview] = []
    size = 0
    for view in views:
        view = view.cast("B")
        offset = 0
        while offset < view.nbytes:
            piece = view[offset : offset + chunk_bytes - size]
            offset += piece.nbytes
            parts.append(piece)
            size += piece.nbytes
            if size == chunk_bytes:
                yield parts
                parts, size = [], 0
    if parts:
        yield parts


def iter_chunks(views: list[memoryview], chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> Iterator[bytes]:
    """:func:`iter_chunk_parts`, each chunk joined into one ``bytes``."""
    for parts in iter_chunk_parts(views, chunk_bytes):
        yield parts[0].tobytes() if len(parts) == 1 else b"".join(parts)


def transfer_seconds(nbytes: int, min_rate: float) -> float:
    """Seconds moving ``nbytes`` of a payload may take at ``min_rate`` bytes per second: what
    a client adds to a call's fixed deadline, so that a large model over a slow link is not
    cut off attempt after attempt (each retry of a transfer starts from its first byte)."""
    return nbytes / min_rate


def validate_meta(meta: PayloadMeta, *, max_bytes: int) -> None:
    """Reject descriptions that are inconsistent or larger than ``max_bytes``."""
    tensors = meta.tensors
    small = len(tensors) <= 1024 and sum(len(t.name) for t in tensors) <= 1 << 16
    expected = _cached_tensors_bytes(tensors) if small else _tensors_bytes(tensors)
    if expected != meta.total_bytes:
        raise PayloadError(
            f"header says {meta.total_bytes} bytes but its tensors need {expected} bytes"
        )
    if meta.total_bytes > max_bytes:
        raise PayloadError(f"payload of {meta.total_bytes} bytes exceeds the limit of {max_bytes}")
    if meta.algorithm != CHECKSUM_ALGORITHM:
        raise PayloadError(
            f"checksum algorithm {meta.algorithm!r} is not supported (use {CHECKSUM_ALGORITHM!r})"
        )
    if len(meta.checksum) != _DIGEST_BYTES:
        raise PayloadError(f"the payload checksum must be {_DIGEST_BYTES} bytes")


def _tensors_bytes(tensors: tuple[TensorMeta, ...]) -> int:
    """The bytes ``tensors`` need, once they are checked."""
    if not tensors:
        raise PayloadError("the payload describes no tensors")
    seen: set[str] = set()
    expected = 0
    for t in tensors:
        name = shown(t.name)
        if not t.name or t.name in seen:
            raise PayloadError(f"tensor names must be unique and non-empty, got {name}")
        if len(t.name) > MAX_NAME_CHARS:
            raise PayloadError(f"tensor name {name} is longer than {MAX_NAME_CHARS} characters")
        seen.add(t.name)
        try:
            dtype = np.dtype(t.dtype)
        except TypeError as exc:
            raise PayloadError(f"tensor {name}: unknown dtype {shown(t.dtype)}") from exc
        if dtype.kind not in _ALLOWED_KINDS or dtype.byteorder == ">":
            raise PayloadError(
                f"tensor {name}: dtype {shown(t.dtype)} is not little-endian numeric"
            )
        if len(t.shape) > _MAX_NDIM or any(d < 0 for d in t.shape):
            raise PayloadError(f"tensor {name}: invalid shape {list(t.shape[:_MAX_NDIM])}")
        # numpy refuses shapes whose non-zero dimensions multiply past its address space
        # (even when another dimension is 0): refuse them here, as bad input
        if math.prod(max(d, 1) for d in t.shape) * dtype.itemsize >= _MAX_TENSOR_BYTES:
            raise PayloadError(f"tensor {name}: shape {list(t.shape)} is impossibly large")
        expected += t.nbytes
    return expected


def shown(text: str, limit: int = 64) -> str:
    """``repr(text)`` cut to ``limit`` characters: for names a peer chose, quoted in errors and
    logs (a 2 MB tensor name must not become a 2 MB error message)."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"...({len(text)} chars)"


_cached_tensors_bytes = functools.lru_cache(maxsize=16)(_tensors_bytes)
""":func:`_tensors_bytes` remembering the last valid descriptions (a fleet sends the same
model's with every update); only small ones are passed to it, so it holds little memory."""


class BufferPool:
    """Large receive buffers kept for the next payload of the same size.

    A fresh buffer above glibc's mmap threshold is mapped anew, so each of its pages costs a
    fault and a zero-fill (~4 ms for 40 MB on the reference VM, an eighth of a download's CPU).
    A kept buffer is handed out again only once nothing else refers to it: every array decoded
    from it, and every view, slice or memoryview of one of those, holds a reference to it, so
    CPython's reference count says when the model it held is gone. It keeps the newest
    ``slots`` buffers: two let a caller hold the previous model while the next one arrives.
    Buffers under ``min_bytes`` come from the allocator's heap at no such cost and are not
    kept. Where the reference count cannot be trusted for this (an interpreter other than
    CPython, or a free-threaded build), nothing is kept."""

    def __init__(self, slots: int = 2, min_bytes: int = 1 << 20) -> None:
        self._slots = slots if _REFCOUNT_EXACT else 0
        self._min_bytes = min_bytes
        self._held: list[npt.NDArray[np.uint8]] = []

    def get(self, nbytes: int) -> npt.NDArray[np.uint8]:
        """A buffer of ``nbytes``: a kept one that nothing uses any more, or a new one (kept
        if large enough). Its contents are undefined."""
        for buffer in self._held:
            # (the references of a free buffer: this list, `buffer`, getrefcount's argument)
            if buffer.nbytes == nbytes and sys.getrefcount(buffer) <= 3:
                return buffer
        buffer = np.empty(nbytes, dtype=np.uint8)
        if self._slots and nbytes >= self._min_bytes:
            self._held.append(buffer)
            del self._held[: -self._slots]
        return buffer

    def clear(self) -> None:
        """Let go of every kept buffer (arrays still using one keep it alive)."""
        self._held.clear()


_REFCOUNT_EXACT = sys.implementation.name == "cpython" and not sysconfig.get_config_var(
    "Py_GIL_DISABLED"
)
"""Whether an object's reference count is its number of holders (BufferPool relies on it)."""


class Assembler:
    """Collects the chunks of one payload into a preallocated buffer and decodes it.

    With ``keep=False`` it only checks them (size, checksum) and keeps no copy: for a
    receiver that stores the chunks elsewhere (the server writes an update's file as it
    arrives and maps the arrays from there). With ``borrow``, a payload that arrives in one
    chunk is not copied either: the arrays are read-only views of that chunk (the server's
    small updates; a robot needs arrays it can train in place). With ``pool``, the buffer
    comes from it (a robot's downloads, model after model)."""

    def __init__(
        self,
        meta: PayloadMeta,
        *,
        max_bytes: int,
        keep: bool = True,
        borrow: bool = False,
        pool: BufferPool | None = None,
    ) -> None:
        validate_meta(meta, max_bytes=max_bytes)
        self.meta = meta
        self._pool = pool
        self._keep = keep
        self._borrow = keep and borrow
        self._borrowed: bytes | memoryview | None = None
        # np.empty, not bytearray: no zero-fill pass over a buffer about to be overwritten
        # (allocated at the first chunk, which a borrowing assembler may not need it for)
        self._buffer: npt.NDArray[np.uint8] | None = None
        self._filled = 0
        self._digest = xxhash.xxh3_128()  # updated per chunk: hashing overlaps the transfer

    def feed(self, chunk: bytes | memoryview) -> None:
        end = self._filled + len(chunk)
        if end > self.meta.total_bytes:
            raise PayloadError(f"received more than the announced {self.meta.total_bytes} bytes")
        if self._borrow and self._filled == 0 and end == self.meta.total_bytes:
            self._borrowed = chunk  # the whole payload at once: kept as it came
        elif self._keep:  # (a numpy copy releases the GIL, a memoryview one does not)
            if self._buffer is None:
                total = self.meta.total_bytes
                self._buffer = (
                    np.empty(total, dtype=np.uint8) if self._pool is None else self._pool.get(total)
                )
            self._buffer[self._filled : end] = np.frombuffer(chunk, dtype=np.uint8)
        self._digest.update(chunk)
        self._filled = end

    def verify(self) -> None:
        """Check that the whole payload arrived intact (size and checksum)."""
        if self._filled != self.meta.total_bytes:
            raise PayloadError(
                f"transfer truncated: got {self._filled} of {self.meta.total_bytes} bytes"
            )
        if self._digest.digest() != self.meta.checksum:
            raise PayloadError("checksum mismatch: the payload was corrupted in transit")

    def finish(self) -> dict[str, NDArray]:
        """Check completeness and checksum, then return the arrays (views of one buffer)."""
        if not self._keep:
            raise ValueError("this Assembler keeps no copy of the payload (keep=False)")
        self.verify()
        if self._borrowed is not None:
            return decode(self.meta, self._borrowed)
        if self._buffer is None:  # (an empty payload)
            self._buffer = np.empty(0, dtype=np.uint8)
        return decode(self.meta, self._buffer)


def decode(
    meta: PayloadMeta, buffer: bytes | bytearray | memoryview | npt.NDArray[np.uint8]
) -> dict[str, NDArray]:
    """Split a verified buffer into named arrays (no copy; writable if ``buffer`` is)."""
    out: dict[str, NDArray] = {}
    offset = 0
    for t in meta.tensors:
        dtype = np.dtype(t.dtype)
        count = math.prod(t.shape)
        array = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset)
        out[t.name] = array.reshape(t.shape)
        offset += count * dtype.itemsize  # (t.nbytes would make its dtype again)
    return out
