"""Update files recycled as spares: a folded update's file is overwritten in place by the
next update of its size (``StateStore.remove_update_files`` / ``open_update``)."""

from __future__ import annotations

import gc
import os
from pathlib import Path

import numpy as np
import pytest
from fed_helpers import update_record

from fedrl.codec import prepare
from fedserver.store import CorruptFileError, StateStore, UpdateRecord, read_tensors

Model = dict[str, np.ndarray]


def _model(seed: int, size: int = 3000) -> Model:
    rng = np.random.default_rng(seed)
    return {
        "w": rng.standard_normal(size, dtype=np.float32),
        "b": rng.standard_normal(7, dtype=np.float32),
    }


def _save(store: StateStore, update_id: str, model: Model, *, map_arrays: bool = False) -> Model:
    """Stream ``model`` into its update file and save the update, as the server does; with
    ``map_arrays`` the arrays mapped from the file are returned (and kept alive by the
    caller), otherwise the model itself."""
    meta, views = prepare(model)
    writer = store.open_update(update_id, meta)
    try:
        for view in views:
            writer.write(view)
        arrays = writer.arrays() if map_arrays else model
        record = update_record(update_id)
        store.save_update(record, arrays, writer)
    finally:
        writer.abort()  # (a no-op once committed)
    return arrays


def _record(store: StateStore, update_id: str) -> UpdateRecord:
    found = store.find_update(update_id)
    assert found is not None
    return found


def _spares(store: StateStore | Path) -> list[str]:
    updates = store.updates if isinstance(store, StateStore) else store
    return sorted(p.name for p in updates.glob(".spare.*.tmp"))


def _assert_equal(got: Model, want: Model) -> None:
    assert list(got) == list(want)
    for name, array in want.items():
        np.testing.assert_array_equal(got[name], array)


def test_a_folded_update_file_is_overwritten_by_the_next_update_of_its_size(
    store: StateStore,
) -> None:
    # Prepare: an update saved, then folded into a version
    _save(store, "round1-a", _model(1))
    inode = os.stat(store.updates / "round1-a.fedrlt").st_ino
    store.remove_update_files(["round1-a"])
    assert not (store.updates / "round1-a.fedrlt").exists()
    assert len(_spares(store)) == 1
    # Execute: the next round's update, of the same layout and id length
    second = _model(2)
    _save(store, "round2-a", second)
    # Assert: it went into the spare (same inode), which is used up, and reads back as
    # itself, its header naming it
    assert os.stat(store.updates / "round2-a.fedrlt").st_ino == inode
    assert _spares(store) == []
    _assert_equal(store.load_update(_record(store, "round2-a")), second)


def test_spares_last_one_version_and_a_size_only_takes_its_own(store: StateStore) -> None:
    # Prepare: two folded updates of one size
    _save(store, "u1", _model(1))
    _save(store, "u2", _model(2))
    store.remove_update_files(["u1", "u2"])
    assert len(_spares(store)) == 2
    # Execute: an update of another size takes no spare; the next version folds it
    other = _model(3, size=5000)
    _save(store, "u3", other)
    assert len(_spares(store)) == 2
    _assert_equal(store.load_update(_record(store, "u3")), other)
    store.remove_update_files(["u3"])
    # Assert: the two spares unused for a version are gone; u3's file is the spare now
    assert len(_spares(store)) == 1
    store.remove_update_files([])
    assert _spares(store) == []
    assert sorted(p.name for p in store.updates.iterdir()) == []


def test_a_spare_that_vanished_gives_a_new_file(store: StateStore) -> None:
    # Prepare: a spare, then removed behind the store's back
    _save(store, "u1", _model(1))
    store.remove_update_files(["u1"])
    (spare,) = _spares(store)
    (store.updates / spare).unlink()
    # Execute: the next update of that size
    second = _model(2)
    _save(store, "u2", second)
    # Assert: written to a new file, whole
    _assert_equal(store.load_update(_record(store, "u2")), second)


def test_a_file_whose_arrays_are_still_mapped_is_deleted_not_recycled(store: StateStore) -> None:
    # Prepare: an update whose arrays are mapped from its file and still held
    first = _model(1)
    held = _save(store, "u1", first, map_arrays=True)
    # Execute: fold it, then write the next update of the same size
    store.remove_update_files(["u1"])
    spares_while_mapped = _spares(store)
    _save(store, "u2", _model(2))
    # Assert: the mapped file was not made a spare, so the held arrays did not change
    assert spares_while_mapped == []
    _assert_equal(held, first)
    # ... and once nothing maps a file any more, it is recycled
    held2 = _save(store, "u3", _model(3), map_arrays=True)
    del held2
    gc.collect()
    store.remove_update_files(["u2", "u3"])
    assert len(_spares(store)) == 2


def test_a_file_that_holds_another_update_is_refused_as_damaged(store: StateStore) -> None:
    # Prepare: what a power cut can leave after an in-place overwrite: the file under one
    # update's name, whole and valid, still holding the update written there before
    _save(store, "old-update", _model(1))
    _save(store, "new-update", _model(2))
    old = (store.updates / "old-update.fedrlt").read_bytes()
    (store.updates / "new-update.fedrlt").write_bytes(old)
    # Execute / Assert: loaded as the new update, it is refused (the server then drops
    # it as lost and its robot sends it again); read without a name, it still reads
    with pytest.raises(CorruptFileError, match="holds update 'old-update'"):
        store.load_update(_record(store, "new-update"))
    _assert_equal(read_tensors(store.updates / "new-update.fedrlt"), _model(1))
    _assert_equal(store.load_update(_record(store, "old-update")), _model(1))


def test_spares_are_deleted_on_close_and_a_restart_keeps_none(tmp_path: Path) -> None:
    # Prepare
    store = StateStore(tmp_path / "state")
    _save(store, "u1", _model(1))
    store.remove_update_files(["u1"])
    assert len(_spares(store)) == 1
    # Execute: close, and a spare left by a crash (a copy of one, made by hand)
    store.close()
    assert _spares(tmp_path / "state" / "updates") == []
    (tmp_path / "state" / "updates" / ".spare.9.tmp").write_bytes(b"x" * 100)
    reopened = StateStore(tmp_path / "state")
    try:
        # Assert: the restart cleaned it up
        assert _spares(reopened) == []
    finally:
        reopened.close()
