"""An update's row and its file stay in step: a discarded update (its robot's credential was
revoked) stays discarded after a power cut, and the file of an update whose row could not be
written is removed (``StateStore.discard_updates``, ``StateStore.save_update``)."""

from __future__ import annotations

import asyncio
import os
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model, update_record
from live_server import LiveServer
from powercut import PowerCut

import fedserver.store as store_module
from fedrl.codec import prepare
from fedserver.config import ServerConfig
from fedserver.store import StateStore


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


class _DurableCut(PowerCut):
    """The power cut of ``tests/powercut.py`` that also keeps every transaction the store
    commits with ``synchronous=FULL`` under group commit (``StateStore._transaction(durable=
    True)``): SQLite syncs the WAL at such a commit, which makes it and every transaction
    before it durable."""

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        super().install(monkeypatch)
        real_exit = store_module._Transaction.__exit__

        def exit_(tx: Any, exc_type: Any, exc: Any, tb: Any) -> None:
            real_exit(tx, exc_type, exc, tb)
            if exc_type is None and tx._synchronous is not None:  # committed, synced
                database = tx._db.execute("PRAGMA database_list").fetchone()[2]
                self.snapshot(Path(database).parent)

        monkeypatch.setattr(store_module._Transaction, "__exit__", exit_)


async def test_a_revoked_robots_update_stays_discarded_after_a_power_cut(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a group-commit server, robots a and b; a's update waits for b's
    cut = _DurableCut()
    cut.install(monkeypatch)
    config = ServerConfig(
        state_dir=tmp_path / "state", listen="127.0.0.1:0", rounds=1, min_clients=1, norm_bound=0
    )
    initial = make_model(21)
    srv = LiveServer(config)
    await srv.start()
    try:
        async with srv.client("a") as a, srv.client("b") as b:
            await a.join()
            await b.join()
            await srv.publish_initial(initial)
            await a.push(_plus(initial, 5.0), base_version=0, num_samples=1, update_id="a1")
        # the kernel writes a1's file back in its own time; revoking a's credential commits
        # with synchronous=FULL (fedserver.auth) on the same WAL: a1's row is durable too
        a1 = srv.store.updates / "a1.fedrlt"
        cut.unsynced.discard(os.path.abspath(a1))
        a1_bytes = a1.read_bytes()
        srv.revoke("a")
        cut.snapshot(config.state_dir)
        # Execute: the server drops a's update (its credential watcher), then the power fails
        for _ in range(100):
            if srv.coordinator.status().pending_updates == 0:
                break
            await asyncio.sleep(0.1)
        dropped = srv.coordinator.status().pending_updates == 0
    finally:
        await srv.stop()
    cut.cut(config.state_dir)
    if not a1.exists():  # its unlink, not followed by a sync of the directory, is undone too
        a1.write_bytes(a1_bytes)
    srv = LiveServer(config)
    await srv.start()
    try:
        status = srv.coordinator.status()
        row = srv.store.find_update("a1")
        a1_back = a1.exists()
        async with srv.client("b") as b:
            await b.push(_plus(initial, 1.0), base_version=0, num_samples=1)
            v1 = await b.wait_for_model(0, timeout=10)
    finally:
        await srv.stop()
    # Assert: after the cut a1 is still discarded, and version 1 is b's update alone
    assert dropped
    assert status.pending_updates == 0
    assert row is not None and row.applied_version == -1
    assert not a1_back  # (the start removed the file no pending row refers to)
    np.testing.assert_allclose(
        np.asarray(v1.weights["fc1.bias"], np.float64), initial["fc1.bias"] + 1.0, rtol=1e-6
    )


# -- an update whose row cannot be written --------------------------------------------------
def _save(store: StateStore, update_id: str, model: Model, *, streamed: bool) -> None:
    """Save ``model`` as update ``update_id``, streamed into its file as the server does an
    upload, or written from the arrays (as the initial model is)."""
    record = update_record(update_id)
    if not streamed:
        store.save_update(record, model)
        return
    meta, views = prepare(model)
    writer = store.open_update(update_id, meta)
    try:
        for view in views:
            writer.write(view)
        store.save_update(record, model, writer)
    finally:
        writer.abort()  # (what the server does in every case: a no-op once committed)


def _refuse_update_rows(store: StateStore, refuse: bool) -> None:
    """Make SQLite refuse (or take again) rows of updates, as a full disk would."""
    if refuse:
        store._db.execute(
            "CREATE TEMP TRIGGER refuse_updates BEFORE INSERT ON updates "
            "BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END"
        )
    else:
        store._db.execute("DROP TRIGGER refuse_updates")


@pytest.mark.parametrize("streamed", [True, False], ids=["streamed", "from-arrays"])
def test_an_update_whose_row_cannot_be_written_leaves_no_file(
    store: StateStore, streamed: bool
) -> None:
    model = make_model(22)
    _refuse_update_rows(store, True)
    # Execute: the row's insert fails after the file was renamed into place
    with pytest.raises(sqlite3.Error, match="disk is full"):
        _save(store, "u1", model, streamed=streamed)
    left = sorted(p.name for p in store.updates.iterdir())
    # ...and the same update, once the disk has room again, is saved normally
    _refuse_update_rows(store, False)
    _save(store, "u1", model, streamed=streamed)
    record = store.find_update("u1")
    assert record is not None
    stored = store.load_update(record)
    # Assert: the failed save left no file (nor a row); the second one is whole
    assert left == []
    assert [r.update_id for r in store.pending_updates()] == ["u1"]
    for name, array in model.items():
        np.testing.assert_array_equal(stored[name], array)


def test_a_refused_second_save_of_an_update_keeps_the_first_ones_file(
    store: StateStore,
) -> None:
    # Prepare: update u1 saved; the same update id saved again fails on its row (the primary
    # key), as it would if a duplicate slipped past the coordinator's check
    model = make_model(23)
    _save(store, "u1", model, streamed=True)
    with pytest.raises(sqlite3.IntegrityError):
        _save(store, "u1", model, streamed=True)
    record: Any = store.find_update("u1")
    stored = store.load_update(record)
    # Assert: the saved update's file is still there, whole
    for name, array in model.items():
        np.testing.assert_array_equal(stored[name], array)
