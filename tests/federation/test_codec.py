"""The payload codec: round trips, chunking, and every way a transfer can be wrong."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from google.protobuf.message import DecodeError

from fedrl.codec import (
    Assembler,
    BufferPool,
    PayloadError,
    PayloadMeta,
    TensorMeta,
    decode,
    iter_chunk_parts,
    iter_chunks,
    prepare,
)
from fedrl.v1 import federation_pb2 as pb
from fedrl.wire import (
    CHUNKS_FIELD_NUMBER,
    DATA_FIELD_NUMBER,
    chunk_list_parser,
    chunk_list_parts,
    chunk_parser,
    data_chunk_parts,
    encode_data_chunk,
    meta_from_pb,
    meta_to_pb,
    serialize_chunk,
)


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


@pytest.mark.parametrize("size", [0, 1, 127, 128, 16_383, 16_384, 1 << 20, (1 << 20) + 3])
@pytest.mark.parametrize("message", [pb.UpdateChunk, pb.ModelChunk])
def test_pre_encoded_data_chunk_is_exactly_the_protobuf_encoding(size: int, message: Any) -> None:
    # Prepare: the payload in three uneven parts, as iter_chunk_parts may give it
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    view = memoryview(data)
    parts = [view[: size // 3], view[size // 3 : size // 2], view[size // 2 :]]
    # Execute
    encoded = encode_data_chunk(parts)
    # Assert: byte-identical to the generated code's serialization, and it parses back
    assert encoded == message(data=data).SerializeToString()
    parsed = message.FromString(encoded)
    assert parsed.WhichOneof("kind") == "data" and parsed.data == data
    assert serialize_chunk(encoded) is encoded
    assert serialize_chunk(message(data=b"x")) == message(data=b"x").SerializeToString()


def test_data_is_field_2_bytes_in_both_chunk_messages() -> None:
    for message in (pb.UpdateChunk, pb.ModelChunk):
        field = message.DESCRIPTOR.fields_by_name["data"]
        assert field.number == DATA_FIELD_NUMBER
        assert field.type == field.TYPE_BYTES


def test_chunk_parts_copy_nothing_and_join_to_the_chunks() -> None:
    model = {f"t{i}": np.arange(i * 7 + 1, dtype=np.float32) for i in range(6)}
    _, views = prepare(model)
    parts = list(iter_chunk_parts(views, 64))
    assert [b"".join(p) for p in parts] == list(iter_chunks(views, 64))
    assert all(isinstance(piece, memoryview) for p in parts for piece in p)
    assert all(sum(piece.nbytes for piece in p) == 64 for p in parts[:-1])


@pytest.mark.parametrize("size", [0, 1, 127, 128, 16_384, (1 << 20) + 3])
@pytest.mark.parametrize("message", [pb.UpdateChunk, pb.ModelChunk])
def test_chunk_parser_returns_data_without_a_copy_and_other_messages_parsed(
    size: int, message: Any
) -> None:
    # Prepare: a data chunk as the sender encodes it, and messages that are not data alone
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    raw = encode_data_chunk([memoryview(data)])
    parse = chunk_parser(message)
    # Execute
    got = parse(raw)
    # Assert: the data chunk is a view into the received bytes; the others parse as usual
    assert isinstance(got, memoryview) and got.tobytes() == data and got.obj is raw
    twice = raw + message(data=b"xy").SerializeToString()  # data, then data again
    parsed = parse(twice)
    assert isinstance(parsed, message) and parsed.data == b"xy"
    truncated = raw[:-1] if size else raw + b"\x00"
    with pytest.raises(DecodeError):
        parse(truncated)
    header = message(header={}).SerializeToString()
    parsed = parse(header)
    assert isinstance(parsed, message) and parsed.WhichOneof("kind") == "header"


@pytest.mark.parametrize(
    ("container", "message"), [(pb.UpdateChunks, pb.UpdateChunk), (pb.ModelChunks, pb.ModelChunk)]
)
def test_a_chunk_list_is_the_protobuf_encoding_and_parses_back_without_copies(
    container: Any, message: Any
) -> None:
    # Prepare: a header, then two data chunks (one of them in two pieces), as ExchangeSmall
    rng = np.random.default_rng(4)
    first, second = (rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in (300, 129))
    head = message(header={}).SerializeToString()
    pieces = [[head], data_chunk_parts([memoryview(first)[:100], memoryview(first)[100:]])]
    pieces.append(data_chunk_parts([second]))
    # Execute
    raw = b"".join(chunk_list_parts(pieces))
    got = chunk_list_parser(container, message)(raw)
    # Assert: what the generated code encodes, and the data come back as views into it
    expected = container(chunks=[message(header={}), message(data=first), message(data=second)])
    assert raw == expected.SerializeToString()
    assert isinstance(got[0], message) and got[0].WhichOneof("kind") == "header"
    assert [bytes(g) for g in got[1:]] == [first, second]
    assert all(isinstance(g, memoryview) and g.obj is raw for g in got[1:])
    assert chunk_list_parser(container, message)(b"") == []


def test_a_chunk_list_with_other_fields_or_cut_short_is_left_to_protobuf() -> None:
    parse = chunk_list_parser(pb.UpdateChunks, pb.UpdateChunk)
    raw = pb.UpdateChunks(chunks=[pb.UpdateChunk(data=b"abc")]).SerializeToString()
    unknown = raw + bytes([2 << 3 | 0, 5])  # a field 2 (a later addition) after the chunks
    got = parse(unknown)
    assert len(got) == 1 and isinstance(got[0], pb.UpdateChunk) and got[0].data == b"abc"
    with pytest.raises(DecodeError):
        parse(raw[:-1])


def test_chunks_is_field_1_in_both_chunk_lists() -> None:
    for container in (pb.UpdateChunks, pb.ModelChunks):
        field = container.DESCRIPTOR.fields_by_name["chunks"]
        assert field.number == CHUNKS_FIELD_NUMBER and field.is_repeated
        assert field.message_type is not None
        assert field.message_type.name == container.__name__.removesuffix("s")


def test_assembler_without_a_copy_checks_size_and_checksum() -> None:
    # Prepare
    meta, views = prepare({"x": np.arange(100, dtype=np.float32)})
    chunks = list(iter_chunks(views, 64))
    # Execute / Assert: a whole payload verifies, but gives no arrays (it kept none)
    whole = Assembler(meta, max_bytes=1 << 20, keep=False)
    for c in chunks:
        whole.feed(c)
    whole.verify()
    with pytest.raises(ValueError, match="keeps no copy"):
        whole.finish()
    short = Assembler(meta, max_bytes=1 << 20, keep=False)
    short.feed(chunks[0])
    with pytest.raises(PayloadError, match="truncated"):
        short.verify()
    flipped = Assembler(meta, max_bytes=1 << 20, keep=False)
    flipped.feed(bytes([chunks[0][0] ^ 1]) + chunks[0][1:])
    for c in chunks[1:]:
        flipped.feed(c)
    with pytest.raises(PayloadError, match="checksum"):
        flipped.verify()


def test_remembered_descriptions_convert_exactly_whatever_the_order_of_models() -> None:
    # Prepare: more layouts than the conversions remember, each sent twice with other values
    rng = np.random.default_rng(11)
    layouts = [{"w": (k + 1, 3), "b": (k + 1,)} for k in range(20)]
    for _ in range(2):
        for layout in [*layouts, *reversed(layouts)]:
            model = {n: rng.normal(size=s).astype(np.float32) for n, s in layout.items()}
            # Execute
            meta, _ = prepare(model)
            message = meta_to_pb(meta)
            back = meta_from_pb(pb.Payload.FromString(message.SerializeToString()))
            # Assert: exactly this model's description both ways, its own checksum included
            assert [(t.name, t.shape) for t in meta.tensors] == list(layout.items())
            assert [(t.name, tuple(t.shape)) for t in message.tensors] == list(layout.items())
            assert message.checksum == meta.checksum and message.total_bytes == meta.total_bytes
            assert back == meta
            message.tensors[0].name = "changed"  # (a caller's message is its own)
            assert meta_to_pb(meta).tensors[0].name == "w"


def test_a_description_differing_only_in_dtype_or_order_is_not_taken_for_another() -> None:
    base = {"a": np.zeros(4, np.float32), "b": np.zeros(2, np.float32)}
    metas = [
        prepare(base)[0],
        prepare({"a": np.zeros(4, np.float64), "b": base["b"]})[0],
        prepare({"b": base["b"], "a": base["a"]})[0],
    ]
    again = prepare(dict(base))[0]
    assert again.tensors is metas[0].tensors  # (remembered: the same tuple)
    parsed = [meta_from_pb(meta_to_pb(m)) for m in metas]
    assert parsed == metas and len({p.tensors for p in parsed}) == 3


def test_a_borrowing_assembler_keeps_a_whole_payload_as_it_came_and_copies_a_cut_one() -> None:
    model: dict[str, Any] = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(2)}
    meta, views = prepare(model)
    whole = b"".join(views)
    # Execute: the payload in one chunk, borrowed; in two chunks, borrowed; in one, owned
    borrowed = Assembler(meta, max_bytes=1 << 20, borrow=True)
    borrowed.feed(memoryview(whole))
    cut = Assembler(meta, max_bytes=1 << 20, borrow=True)
    for piece in iter_chunks(views, 10):
        cut.feed(piece)
    owned = Assembler(meta, max_bytes=1 << 20)
    owned.feed(whole)
    got = [a.finish() for a in (borrowed, cut, owned)]
    # Assert: the same arrays; only the whole borrowed one is a read-only view of the chunk
    for arrays in got:
        for name, array in model.items():
            np.testing.assert_array_equal(arrays[name], array)
    assert all(not a.flags.writeable and np.shares_memory(a, np.frombuffer(whole, np.uint8))
               for a in got[0].values())  # fmt: skip
    assert all(a.flags.writeable for arrays in got[1:] for a in arrays.values())
    corrupt = Assembler(meta, max_bytes=1 << 20, borrow=True)
    corrupt.feed(bytes([whole[0] ^ 1]) + whole[1:])
    with pytest.raises(PayloadError, match="checksum"):
        corrupt.finish()


def test_a_pooled_buffer_is_handed_out_again_only_once_nothing_refers_to_it() -> None:
    # Prepare: a pool of two slots; a model of 2 MiB decoded from its first buffer
    pool = BufferPool(slots=2, min_bytes=1 << 20)
    size = 2 << 20
    meta = PayloadMeta((TensorMeta("w", "<f4", (size // 4,)),), size, b"")
    first = pool.get(size)
    address = first.ctypes.data
    model = decode(meta, first)
    del first
    # Execute / Assert: while a view of one of its arrays lives, the buffer is not given out
    view = model["w"][10:20].data  # (a memoryview)
    del model
    second = pool.get(size)
    assert second.ctypes.data != address
    del view  # ... and once nothing refers to it, it is
    again = pool.get(size)
    assert again.ctypes.data == address
    del again
    # a third size pushes the oldest buffer out (two slots): the second is what is left
    kept = second.ctypes.data
    other = pool.get(3 << 20)
    del second
    assert pool.get(size).ctypes.data == kept
    assert pool.get(3 << 20).ctypes.data != other.ctypes.data  # (in use: never handed out)


def test_a_pool_keeps_no_small_buffer_and_clear_lets_go_of_all() -> None:
    pool = BufferPool(slots=2, min_bytes=1 << 20)
    assert pool.get(1000) is not pool.get(1000)
    large = pool.get(2 << 20)
    assert pool.get(2 << 20) is not large  # (in use: `large` holds it)
    address = large.ctypes.data
    del large
    assert pool.get(2 << 20).ctypes.data == address
    pool.clear()
    assert all(pool.get(2 << 20) is not pool.get(2 << 20) for _ in range(3))
