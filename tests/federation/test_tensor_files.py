"""The state directory's tensor files: streamed writes, commit and abort, clipping on upload."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import make_model

from fedrl.codec import iter_chunks, prepare
from fedserver.store import TensorFileWriter, read_tensors, write_tensors_atomic


def test_streamed_file_reads_back_as_the_arrays_in_any_chunking(tmp_path: Path) -> None:
    # Prepare
    model = make_model(3)
    meta, views = prepare(model)
    path = tmp_path / "u.fedrlt"
    writer = TensorFileWriter(path, meta)
    # Execute: odd-sized chunks, as they might arrive from a client
    for chunk in iter_chunks(views, 37):
        writer.write(chunk)
    assert not path.exists()  # nothing under the final name before commit
    writer.commit()
    writer.abort()  # a no-op once committed
    # Assert
    back = read_tensors(path)
    assert list(back) == list(model)
    for name, array in model.items():
        np.testing.assert_array_equal(back[name], array)
    assert [p.name for p in tmp_path.iterdir()] == ["u.fedrlt"]


def test_arrays_are_mapped_from_the_file_aligned_and_outlive_its_removal(tmp_path: Path) -> None:
    # Prepare: a model with an odd-sized tensor name list (so the raw header is unaligned)
    model = {"w" * 7: np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.ones(5, "<f8")}
    meta, views = prepare(model)
    writer = TensorFileWriter(tmp_path / "u.fedrlt", meta, sync=False)
    for chunk in iter_chunks(views, 5):
        writer.write(chunk)
    # Execute: map before commit, then commit, then the file goes away
    mapped = writer.arrays()
    writer.commit()
    (tmp_path / "u.fedrlt").unlink()
    # Assert: the same arrays, read-only, aligned (the data starts on 64 bytes), still there
    for name, array in model.items():
        np.testing.assert_array_equal(mapped[name], array)
        assert not mapped[name].flags.writeable and mapped[name].flags.aligned
        assert mapped[name].dtype == array.dtype
    assert mapped["w" * 7].ctypes.data % 64 == 0


def test_arrays_need_every_byte_written(tmp_path: Path) -> None:
    meta, views = prepare(make_model(4))
    writer = TensorFileWriter(tmp_path / "u.fedrlt", meta)
    writer.write(next(iter_chunks(views, 64)))
    with pytest.raises(ValueError, match="wrote"):
        writer.arrays()
    writer.abort()


def test_short_write_cannot_commit_and_abort_leaves_nothing(tmp_path: Path) -> None:
    # Prepare
    meta, views = prepare(make_model(4))
    writer = TensorFileWriter(tmp_path / "u.fedrlt", meta)
    chunks = list(iter_chunks(views, 64))
    for chunk in chunks[:-1]:
        writer.write(chunk)
    # Execute / Assert
    with pytest.raises(ValueError, match=r"wrote \d+ of \d+ bytes"):
        writer.commit()
    writer.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="closed"):
        writer.write(chunks[-1])


def test_atomic_write_matches_streamed_write(tmp_path: Path) -> None:
    model = make_model(5)
    write_tensors_atomic(tmp_path / "a.fedrlt", model)
    meta, views = prepare(model)
    writer = TensorFileWriter(tmp_path / "b.fedrlt", meta)
    for view in views:
        writer.write(view)
    writer.commit()
    assert (tmp_path / "a.fedrlt").read_bytes() == (tmp_path / "b.fedrlt").read_bytes()


@pytest.mark.asyncio
async def test_clipped_update_is_stored_clipped_and_small_one_exactly(server_factory: Any) -> None:
    # Prepare: a server bounding every update's delta to norm 1
    async with server_factory(rounds=2, min_clients=3, clip_norm=1.0) as srv:
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        initial = make_model(6)
        await srv.publish_initial(initial)
        big = {k: v + np.float32(1.0) for k, v in initial.items()}  # norm = sqrt(#params) > 1
        small = dict(initial)
        small["fc1.bias"] = initial["fc1.bias"] + np.float32(0.01)
        # Execute
        await a.push(big, base_version=0, num_samples=1, update_id="big")
        await b.push(small, base_version=0, num_samples=1, update_id="small")
        stored_big = srv.store.load_update(srv.store.find_update("big"))
        stored_small = srv.store.load_update(srv.store.find_update("small"))
        await a.close()
        await b.close()
    # Assert: the big delta was scaled to norm 1 before it was persisted; the small one is
    # the upload byte for byte
    delta = np.concatenate([(stored_big[k] - initial[k]).ravel() for k in initial])
    assert np.linalg.norm(delta) == pytest.approx(1.0, rel=1e-4)
    for name, array in small.items():
        np.testing.assert_array_equal(stored_small[name], array)


def test_files_of_one_layout_keep_their_own_checksums_and_odd_names(tmp_path: Path) -> None:
    # Prepare: the same tensors (names needing JSON escapes) with other values, twice
    names = ['q"uote', "back\\slash", "é", "new\nline"]
    models = [
        {n: np.full(3 + i, float(k), np.float32) for i, n in enumerate(names)} for k in (1, 2)
    ]
    # Execute
    for k, model in enumerate(models):
        write_tensors_atomic(tmp_path / f"{k}.fedrlt", model, sync=False)
    # Assert: each file reads back as its own model (its header's checksum is its own)
    for k, model in enumerate(models):
        back = read_tensors(tmp_path / f"{k}.fedrlt")
        assert list(back) == names
        for name, array in model.items():
            np.testing.assert_array_equal(back[name], array)
