"""The state database's write-ahead log is checkpointed with each version and by the
coordinator's periodic save, never inside an update's insert (which may run on the event
loop): ``StateStore.checkpoint``."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fedserver.store import StateStore, UpdateRecord


def _sizes(root: Path) -> tuple[int, int]:
    """Bytes of the database file and of its WAL."""
    wal = root / "state.db-wal"
    return (root / "state.db").stat().st_size, wal.stat().st_size if wal.exists() else 0


def test_updates_never_checkpoint_and_a_version_does(tmp_path: Path) -> None:
    # Prepare: a store, and more update rows than SQLite's automatic checkpoint (1,000 WAL
    # pages) would let through without copying pages into the database file
    root = tmp_path / "state"
    store = StateStore(root)
    try:
        store.commit_version(0, {"w": np.zeros(3, np.float32)}, round_number=0)
        db_before, _ = _sizes(root)
        ids = [f"u{i:05d}" for i in range(1500)]
        # Execute
        for i, update_id in enumerate(ids):
            record = UpdateRecord(
                update_id=update_id,
                client_id=f"robot-{i}",
                round=1,
                base_version=0,
                num_samples=1,
                metrics={"loss": 0.5},
                received=time.time(),
            )
            store.save_update(record, {"w": np.ones(3, np.float32)})
        db_after_updates, wal_after_updates = _sizes(root)
        store.commit_version(1, {"w": np.ones(3, np.float32)}, round_number=1, applied=ids)
        db_after_version, _ = _sizes(root)
        # Assert: the rows went to the WAL alone; the version's commit copied them over
        assert db_after_updates == db_before
        assert wal_after_updates > 1000 * 4096
        assert db_after_version > db_before
        assert len(store.pending_updates()) == 0
    finally:
        store.close()
    # ... and everything reads back after a reopen
    again = StateStore(root)
    try:
        assert again.latest_version() == 1
        np.testing.assert_array_equal(again.load_model(1)["w"], np.ones(3, np.float32))
    finally:
        again.close()
