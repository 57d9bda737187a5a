"""The payload codec: round trips, chunking, and every way a transfer can be wrong."""

from __future__ import annotations

import numpy as np
import pytest

from fedrl.codec import Assembler, PayloadError, PayloadMeta, TensorMeta, iter_chunks, prepare


def _roundtrip(arrays: dict[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
    meta, views = prepare(arrays)
    assembler = Assembler(meta, max_bytes=1 << 30)
    for piece in iter_chunks(views, chunk):
        assert len(piece) <= chunk
        assembler.feed(piece)
    return assembler.finish()


@pytest.mark.parametrize("chunk", [1, 7, 64, 1 << 20])
def test_roundtrip_preserves_names_order_dtypes_and_values(chunk: int) -> None:
    # Prepare: mixed dtypes, a big-endian array, a non-contiguous view and an empty tensor
    arrays = {
        "w": np.arange(12, dtype=">f4").reshape(3, 4),
        "t": np.arange(20, dtype=np.float64).reshape(4, 5)[:, ::2],
        "n": np.array([1, -2, 3], dtype=np.int64),
        "e": np.zeros((0, 3), dtype=np.float32),
        "b": np.array([True, False]),
    }
    # Execute
    out = _roundtrip(arrays, chunk)
    # Assert
    assert list(out) == list(arrays)
    for name, original in arrays.items():
        np.testing.assert_array_equal(out[name], original)
        assert out[name].shape == original.shape
        assert (
            out[name].dtype == original.dtype.newbyteorder("<") or out[name].dtype == original.dtype
        )
    assert out["w"].dtype.byteorder in "<="


def test_small_tensors_are_coalesced_into_full_chunks() -> None:
    arrays = {f"b{i}": np.ones(4, np.float32) for i in range(10)}  # 10 x 16 bytes
    _, views = prepare(arrays)
    sizes = [len(c) for c in iter_chunks(views, 64)]
    assert sizes == [64, 64, 32]


def test_truncated_transfer_is_rejected() -> None:
    meta, views = prepare({"w": np.ones(100, np.float32)})
    assembler = Assembler(meta, max_bytes=1 << 20)
    assembler.feed(bytes(views[0])[:399])
    with pytest.raises(PayloadError, match="truncated: got 399 of 400"):
        assembler.finish()


def test_overlong_transfer_is_rejected() -> None:
    meta, views = prepare({"w": np.ones(4, np.float32)})
    assembler = Assembler(meta, max_bytes=1 << 20)
    assembler.feed(bytes(views[0]))
    with pytest.raises(PayloadError, match="more than the announced 16 bytes"):
        assembler.feed(b"x")


def test_corrupted_byte_fails_the_checksum() -> None:
    meta, views = prepare({"w": np.ones(4, np.float32)})
    data = bytearray(views[0])
    data[5] ^= 0xFF
    assembler = Assembler(meta, max_bytes=1 << 20)
    assembler.feed(bytes(data))
    with pytest.raises(PayloadError, match="checksum mismatch"):
        assembler.finish()


@pytest.mark.parametrize(
    ("tensors", "total", "message"),
    [
        ((TensorMeta("w", "<f4", (2,)),), 9, "header says 9 bytes but its tensors need 8"),
        ((TensorMeta("w", "<f4", (2,)), TensorMeta("w", "<f4", (1,))), 12, "unique"),
        ((TensorMeta("w", "|O", (1,)),), 8, "not little-endian numeric"),
        ((TensorMeta("w", ">f4", (1,)),), 4, "not little-endian numeric"),
        ((TensorMeta("w", "nonsense", (1,)),), 4, "unknown dtype"),
        ((TensorMeta("w", "<f4", (-1,)),), 0, "invalid shape"),
        ((), 0, "no tensors"),
    ],
)
def test_inconsistent_descriptions_are_rejected(
    tensors: tuple[TensorMeta, ...], total: int, message: str
) -> None:
    meta = PayloadMeta(tensors, total, b"\0" * 16)
    with pytest.raises(PayloadError, match=message):
        Assembler(meta, max_bytes=1 << 20)


def test_oversized_payload_is_rejected_before_allocation() -> None:
    meta = PayloadMeta((TensorMeta("w", "<f4", (1 << 28,)),), 1 << 30, b"\0" * 16)
    with pytest.raises(PayloadError, match="exceeds the limit"):
        Assembler(meta, max_bytes=1 << 20)


def test_object_arrays_cannot_be_sent() -> None:
    with pytest.raises(PayloadError, match="not numeric"):
        prepare({"o": np.array([object()], dtype=object)})
