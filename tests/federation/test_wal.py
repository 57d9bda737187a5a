"""The state database's write-ahead log is checkpointed by the coordinator in a worker thread
after each published version and each periodic save, never inside an update's insert (which
may run on the event loop) nor in a version's commit: ``StateStore.checkpoint``."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import make_model

from fedserver.store import StateStore, UpdateRecord


def _sizes(root: Path) -> tuple[int, int]:
    """Bytes of the database file and of its WAL."""
    wal = root / "state.db-wal"
    return (root / "state.db").stat().st_size, wal.stat().st_size if wal.exists() else 0


def _save(store: StateStore, ids: list[str]) -> None:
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


def test_neither_updates_nor_a_commit_checkpoint_and_a_checkpoint_runs_beside_writes(
    tmp_path: Path,
) -> None:
    # Prepare: a store, and more update rows than SQLite's automatic checkpoint (1,000 WAL
    # pages) would let through without copying pages into the database file
    root = tmp_path / "state"
    store = StateStore(root)
    try:
        store.commit_version(0, {"w": np.zeros(3, np.float32)}, round_number=0)
        db_before, _ = _sizes(root)
        ids = [f"u{i:05d}" for i in range(1500)]
        # Execute
        _save(store, ids)
        db_after_updates, wal_after_updates = _sizes(root)
        store.commit_version(1, {"w": np.ones(3, np.float32)}, round_number=1, applied=ids)
        db_after_version, _ = _sizes(root)
        # a checkpoint in another thread while more updates are written
        checkpoint = threading.Thread(target=store.checkpoint)
        checkpoint.start()
        more = [f"v{i:05d}" for i in range(300)]
        _save(store, more)
        checkpoint.join(30)
        db_after_checkpoint, _ = _sizes(root)
        # Assert: rows and the commit went to the WAL alone; the checkpoint copied them over
        assert not checkpoint.is_alive()
        assert db_after_updates == db_before == db_after_version
        assert wal_after_updates > 1000 * 4096
        assert db_after_checkpoint > db_before
        assert {u.update_id for u in store.pending_updates()} == set(more)
    finally:
        store.close()
    # ... and everything reads back after a reopen
    again = StateStore(root)
    try:
        assert again.latest_version() == 1
        np.testing.assert_array_equal(again.load_model(1)["w"], np.ones(3, np.float32))
        assert len(again.pending_updates()) == 300
    finally:
        again.close()


@pytest.mark.asyncio
async def test_a_published_version_is_followed_by_a_checkpoint_in_a_worker_thread(
    server_factory: Any,
) -> None:
    async with server_factory(rounds=2, min_clients=1) as srv:
        threads: list[str] = []
        checkpoint = srv.store.checkpoint

        def spy() -> None:
            threads.append(threading.current_thread().name)
            checkpoint()

        srv.store.checkpoint = spy
        robot = srv.client("r1")
        await robot.join()
        await srv.publish_initial(make_model(0))
        await robot.push(make_model(1), base_version=0, num_samples=1)
        await robot.wait_for_model(0, timeout=10)
        for _ in range(100):  # (it runs after the publication: bounded wait)
            if len(threads) >= 2:
                break
            await asyncio.sleep(0.05)
        await robot.close()
    # Assert: one after version 0 and one after version 1, none on the event loop's thread
    assert len(threads) >= 2
    assert threading.main_thread().name not in threads
