"""A simulated power cut for a state directory: what was never synced to disk is dropped.

``PowerCut.install(monkeypatch)`` interposes on the file layer of ``fedserver.store`` (its
``os`` module) and records, per file, whether its last write was followed by an fsync; and it
snapshots the SQLite database (``state.db`` and its WAL) at every point the store makes it
durable: after each version's commit, and with ``sync_updates`` after each update's row too.
``cut(state_dir)``, once the server is stopped, does what a power cut can do at worst: every
file with unsynced writes is deleted and the database goes back to its last durable snapshot
(SQLite under ``synchronous=NORMAL`` may lose every transaction since its last sync).
"""

from __future__ import annotations

import os
import types
from pathlib import Path
from typing import Any

import pytest

import fedserver.store as store_module
from fedserver.store import StateStore

_DB_FILES = ("state.db", "state.db-wal")


class PowerCut:
    def __init__(self) -> None:
        self.unsynced: set[str] = set()
        """Files written since their last fsync (absolute paths)."""
        self.fsynced: list[str] = []
        """Names of the files fsynced, in order."""
        self._fds: dict[int, str] = {}
        self._snapshot: dict[str, bytes | None] = {}
        self.snapshots = 0

    # -- the interposed file layer ------------------------------------------------------------
    def _open(self, path: Any, flags: int, mode: int = 0o777) -> int:
        fd = os.open(path, flags, mode)
        self._fds[fd] = os.path.abspath(path)
        return fd

    def _write(self, fd: int, data: Any) -> int:
        self.unsynced.add(self._fds[fd])
        return os.write(fd, data)

    def _writev(self, fd: int, buffers: Any) -> int:
        self.unsynced.add(self._fds[fd])
        return os.writev(fd, buffers)

    def _fsync(self, fd: int) -> None:
        os.fsync(fd)
        if fd in self._fds:
            self.unsynced.discard(self._fds[fd])
            self.fsynced.append(os.path.basename(self._fds[fd]))

    def _close(self, fd: int) -> None:
        self._fds.pop(fd, None)
        os.close(fd)

    def _replace(self, src: Any, dst: Any) -> None:
        os.replace(src, dst)
        src, dst = os.path.abspath(src), os.path.abspath(dst)
        if src in self.unsynced:
            self.unsynced.discard(src)
            self.unsynced.add(dst)
        else:
            self.unsynced.discard(dst)

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        layer = types.SimpleNamespace(
            **{name: getattr(os, name) for name in dir(os) if not name.startswith("__")}
        )
        layer.open, layer.write, layer.fsync = self._open, self._write, self._fsync
        layer.writev = self._writev
        layer.close, layer.replace = self._close, self._replace
        monkeypatch.setattr(store_module, "os", layer)
        commit, save = StateStore.commit_version, StateStore.save_update

        def commit_version(store: StateStore, *args: Any, **kwargs: Any) -> None:
            commit(store, *args, **kwargs)
            self.snapshot(store.root)

        def save_update(store: StateStore, *args: Any, **kwargs: Any) -> None:
            save(store, *args, **kwargs)
            if store.sync_updates:
                self.snapshot(store.root)

        monkeypatch.setattr(StateStore, "commit_version", commit_version)
        monkeypatch.setattr(StateStore, "save_update", save_update)

    # -- the cut ------------------------------------------------------------------------------
    def snapshot(self, root: Path) -> None:
        """Remember the database as it is now on disk (a durable point)."""
        self._snapshot = {
            name: (root / name).read_bytes() if (root / name).exists() else None
            for name in _DB_FILES
        }
        self.snapshots += 1

    def cut(self, root: Path) -> list[str]:
        """Apply the power cut to a stopped server's state directory; returns the files lost."""
        lost = sorted(p for p in self.unsynced if os.path.exists(p))
        for path in lost:
            os.unlink(path)
        self.unsynced.clear()
        (root / "state.db-shm").unlink(missing_ok=True)
        for name, data in self._snapshot.items():
            if data is None:
                (root / name).unlink(missing_ok=True)
            else:
                (root / name).write_bytes(data)
        return [os.path.relpath(p, root) for p in lost]
