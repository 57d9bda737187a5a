"""Durable server state: SQLite for metadata, atomically written raw tensor files.

Layout of a state directory::

    LOCK                     held (flock) by the one server using the directory; names its pid
    state.db                 SQLite (WAL, synchronous=FULL): versions, clients, updates, missed,
                             meta, and the credentials (fedserver.auth)
    models/v00000012.fedrlt     global model version 12 (raw tensor file, see below)
    models/v00000012.opt.fedrlt the strategy's optimiser state after producing version 12, and
                             which strategy wrote it (``SavedState``)
    updates/<update_id>.fedrlt  an accepted update not yet folded into a version (its header
                             names the update)
    updates/.spare.N.tmp     a folded update's file, kept for one version to be overwritten
                             in place by the next update of its size (removed at start)
    corrupt/                 files that failed their checksum at start, kept for inspection

Crash safety comes from ordering: a tensor file is written to a temporary name and renamed
into place *before* the SQLite transaction that refers to it commits. A SIGKILL at any moment
therefore leaves either the old state (plus an unreferenced file, removed on the next start) or
the new one; an update is acknowledged to its client only after its row committed, and the
global version only moves forward.

Power loss is handled by group commit (the default, ``sync_updates=False``): an update's file
and row are handed to the kernel when it arrives (no fsync, SQLite ``synchronous=NORMAL``), and
each new version is made durable in one go before it is published: its model file, the files
of any accepted update it does not fold in, the directory, then the version's transaction
with ``synchronous=FULL``, whose WAL sync also makes every earlier row durable. What a power
cut can lose is therefore bounded to the updates acknowledged since the last published
version; their robots still hold them (a robot keeps its update until it sees a version
published after its acknowledgement) and send them again, and the server, having lost their
rows or dropped their damaged files at start (``update_lost``), takes them as new. With
``sync_updates=True`` every update is fsynced (file and row) before it is acknowledged.

Every tensor file carries checksums (XXH3-128 of its header and of its data), so a flipped bit
or a truncation is found when the file is read, never served: the coordinator then falls back
to the previous kept version (see ``Coordinator.start``).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import itertools
import json
import logging
import mmap
import os
import sqlite3
import struct
import threading
import time
import weakref
import zipfile
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import xxhash

from fedrl.codec import PayloadError, PayloadMeta, TensorMeta, decode, prepare, validate_meta
from fedrl.files import fsync_dir
from fedserver.logfmt import log_event

log = logging.getLogger("fedserver")

Arrays = dict[str, npt.NDArray[np.generic]]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS versions (
    version INTEGER PRIMARY KEY,
    round INTEGER NOT NULL,
    created REAL NOT NULL,
    num_updates INTEGER NOT NULL,
    has_state INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS clients (
    client_id TEXT PRIMARY KEY,
    capabilities TEXT NOT NULL,
    joined REAL NOT NULL,
    last_seen REAL NOT NULL,
    active INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS updates (
    update_id TEXT PRIMARY KEY,
    client_id TEXT NOT NULL,
    round INTEGER NOT NULL,
    base_version INTEGER NOT NULL,
    num_samples INTEGER NOT NULL,
    metrics TEXT NOT NULL,
    received REAL NOT NULL,
    applied_version INTEGER
);
CREATE INDEX IF NOT EXISTS updates_pending ON updates (applied_version);
CREATE TABLE IF NOT EXISTS missed (
    client_id TEXT NOT NULL,
    round INTEGER NOT NULL,
    PRIMARY KEY (client_id, round)
);
"""


@dataclass(frozen=True, kw_only=True)
class UpdateRecord:
    """Metadata of one accepted update (its tensors live in ``updates/<update_id>.fedrlt``)."""

    update_id: str
    client_id: str
    round: int
    base_version: int
    num_samples: int
    metrics: dict[str, float]
    received: float
    applied_version: int | None = None


_WRITTEN_BY = "strategy.written_by"
"""Key of the JSON record (as uint8) of who wrote a state file; the strategies' own keys are
``opt.*`` and ``agg.*`` (``fedserver.strategies.synchronous``)."""


@dataclass(frozen=True, kw_only=True)
class SavedState:
    """A version's strategy state as read back: its arrays and who wrote them."""

    arrays: Arrays
    written_by: dict[str, Any] | None
    """The ``strategy_record`` passed to :meth:`StateStore.commit_version`; None for a version
    without state, or one written before the record was kept."""


@dataclass(frozen=True, kw_only=True)
class ClientRecord:
    client_id: str
    capabilities: dict[str, str]
    joined: float
    """When the client first joined (seconds since the epoch)."""
    last_seen: float
    """When it was last heard from (any call; written out every 30 s by the coordinator)."""
    active: bool


_MAGIC_V1 = b"FEDRLT1\n"
_MAGIC = b"FEDRLT2\n"
_DIGEST = 16
_MAX_HEADER = 64 << 20
_ALIGN = 64


class CorruptFileError(ValueError):
    """A tensor file is truncated, malformed or fails its checksum."""


class StateDirLockedError(OSError):
    """Another server holds the state directory."""


def _file_header(meta: PayloadMeta, update_id: str = "") -> bytes:
    """The file's header, its JSON padded with spaces so the data starts on a 64-byte
    boundary (arrays mapped from the file are aligned for every dtype). An update's file
    names its update (``"update"``), which :func:`read_tensors` checks when asked: a file
    overwritten in place (a recycled spare) could otherwise be found after a power cut
    holding, whole and valid, the update it held before."""
    # = json.dumps({"tensors": [[name, dtype, shape], ...], "checksum": hex}), its tensors'
    # part remembered: every update of a run describes the same tensors
    tensors, checksum = _tensors_json(meta.tensors), meta.checksum.hex()
    named = f', "update": {json.dumps(update_id)}' if update_id else ""
    header = f'{{"tensors": {tensors}, "checksum": "{checksum}"{named}}}'.encode()
    fixed = len(_MAGIC) + 8 + _DIGEST
    header += b" " * (-(fixed + len(header)) % _ALIGN)
    digest = xxhash.xxh3_128_digest(header)
    return _MAGIC + struct.pack("<Q", len(header)) + digest + header


@functools.lru_cache(maxsize=16)
def _tensors_json(tensors: tuple[TensorMeta, ...]) -> str:
    return json.dumps([[t.name, t.dtype, list(t.shape)] for t in tensors])


def write_tensors_atomic(
    path: Path, arrays: Mapping[str, npt.NDArray[np.generic]], *, sync: bool = True
) -> None:
    """Write ``arrays`` to ``path`` so that a crash leaves either no file or the whole file.

    Format: ``FEDRLT1\\n``, an 8-byte little-endian header length, a JSON header listing
    (name, dtype, shape) in order, then the raw C-order bytes of each tensor. Raw bytes make
    the durable write about twice as fast as ``.npz`` (no zip framing, no CRC pass).
    """
    meta, views = prepare(arrays)
    writer = TensorFileWriter(path, meta, sync=sync)
    try:
        for view in views:
            writer.write(view)
        writer.commit()
    finally:
        writer.abort()


def _load_sync_file_range() -> Callable[[int, int, int, int], int] | None:
    try:
        fn = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (AttributeError, OSError):  # not Linux: fsync alone does the work
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return cast(Callable[[int, int, int, int], int], fn)


_SYNC_FILE_RANGE = _load_sync_file_range()
_SYNC_FILE_RANGE_WRITE = 2
_tmp_ids = itertools.count()


class TensorFileWriter:
    """A tensor file (format of :func:`write_tensors_atomic`) written as its bytes arrive.

    Bytes go to a temporary file in the target directory; on Linux each write also starts the
    disk writeback of what it wrote (``sync_file_range``), so the ``fsync`` in :meth:`commit`
    waits only for the tail instead of the whole file: an upload's durable write overlaps its
    network transfer. :meth:`commit` fsyncs, renames into place and fsyncs the directory;
    :meth:`abort` (a no-op after commit) removes the temporary file.
    """

    def __init__(
        self,
        path: Path | str,
        meta: PayloadMeta,
        *,
        sync: bool = True,
        header: bytes | None = None,
        reuse: str | None = None,
    ) -> None:
        """``header``: the file's header if already made (:func:`_file_header`); ``reuse``: a
        file of exactly the size this one will have, overwritten in place instead of a new
        file (:meth:`StateStore.open_update`'s spares)."""
        # (paths kept as strings: pathlib's joins cost more than the small update's write)
        self._final = os.fspath(path)
        self.sync = sync
        """False: commit renames without fsync (the data survives the process, not the OS)."""
        if header is None:
            header = _file_header(meta)
        self.meta = meta
        self._data_offset = len(header)
        self.expected = len(header) + meta.total_bytes
        if reuse is not None:
            self._tmp = reuse
            self._fd: int | None = os.open(reuse, os.O_WRONLY)
        else:
            folder, name = os.path.split(self._final)
            self._tmp = os.path.join(folder, f".{name}.{os.getpid()}.{next(_tmp_ids)}.tmp")
            self._fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.mapping: weakref.ref[mmap.mmap] | None = None
        """The last mapping :meth:`arrays` made, while any array of it lives."""
        self._offset = 0
        self._committed = False
        self._header: bytes | None = header
        """Written with the first data (one system call fewer for a small update)."""

    @property
    def path(self) -> Path:
        """The file's final name."""
        return Path(self._final)

    def write(self, data: bytes | memoryview) -> None:
        if self._fd is None:
            raise ValueError(f"{self.path}: writer is closed")
        view = memoryview(data).cast("B")
        start = self._offset
        if self._header is not None:
            header, self._header = self._header, None
            n = os.writev(self._fd, [header, view])
            if n < len(header):  # (a short write: the rest goes the slow way)
                view = memoryview(header[n:] + bytes(view))
            else:
                view = view[n - len(header) :]
            self._offset += n
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._offset += n
        if self.sync and _SYNC_FILE_RANGE is not None:
            _SYNC_FILE_RANGE(self._fd, start, self._offset - start, _SYNC_FILE_RANGE_WRITE)

    def arrays(self) -> Arrays:
        """The tensors as written, mapped read-only from the file (no copy in memory: the
        pages are the ones the writes put in the page cache). Call once every byte is
        written, before or after :meth:`commit`; the mapping outlives a rename or removal."""
        if self._header is not None and self._fd is not None:  # (a payload of no bytes)
            self.write(b"")
        if self._offset != self.expected:
            raise ValueError(f"{self.path}: wrote {self._offset} of {self.expected} bytes")
        fd = os.open(self._final if self._committed else self._tmp, os.O_RDONLY)
        try:
            flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
            mapped = mmap.mmap(fd, self.expected, flags=flags, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        self.mapping = weakref.ref(mapped)
        arrays = decode(self.meta, memoryview(mapped)[self._data_offset :])
        for array in arrays.values():
            array.flags.writeable = False  # (the pages are mapped read-only: a write would crash)
        return arrays

    def commit(self) -> None:
        """Make the file durable under its final name (all announced bytes must be written)."""
        if self._fd is None:
            raise ValueError(f"{self.path}: writer is closed")
        if self._header is not None:  # (a payload of no bytes)
            self.write(b"")
        if self._offset != self.expected:
            raise ValueError(f"{self.path}: wrote {self._offset} of {self.expected} bytes")
        fd, self._fd = self._fd, None
        try:
            if self.sync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(self._tmp, self._final)
        self._committed = True
        if self.sync:
            fsync_dir(Path(self._final).parent)

    def abort(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if not self._committed:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._tmp)


def read_tensors(path: Path, *, update_id: str | None = None) -> Arrays:
    """Read a file written by ``write_tensors_atomic`` (tensor order preserved).

    Raises ``FileNotFoundError`` if it is missing and ``CorruptFileError`` (a ``ValueError``)
    if it is truncated, malformed or fails a checksum, or, given ``update_id``, if it names
    another update. (Files of the first format, ``FEDRLT1``, carry no checksum, and update
    files written before updates were named carry no name; both are still read.)"""
    data = path.read_bytes()
    try:
        return _parse_tensors(data, update_id)
    except CorruptFileError as exc:
        raise CorruptFileError(f"{path}: {exc}") from None


def map_tensors(path: Path, *, update_id: str | None = None) -> tuple[Arrays, mmap.mmap | None]:
    """:func:`read_tensors`, the arrays mapped read-only from the file instead of read into
    memory (its pages are page cache, which the kernel can take back); returns the arrays
    and the mapping they are views of (None for a file too short to map: then read)."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size <= len(_MAGIC):
            return read_tensors(path, update_id=update_id), None
        mapped = mmap.mmap(fh.fileno(), size, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ)
    return _parse_mapped(path, mapped, update_id), mapped


def _parse_mapped(path: Path, mapped: mmap.mmap, update_id: str | None) -> Arrays:
    try:
        return _parse_tensors(memoryview(mapped), update_id, copy=False)
    except CorruptFileError as exc:
        raise CorruptFileError(f"{path}: {exc}") from None


def _parse_tensors(
    data: bytes | memoryview, update_id: str | None = None, *, copy: bool = True
) -> Arrays:
    """The arrays of a tensor file's bytes: copies (writable) if ``copy``, else views of
    ``data``."""
    magic = bytes(data[: len(_MAGIC)])
    if magic not in (_MAGIC, _MAGIC_V1):
        raise CorruptFileError("not a fedrl tensor file")
    v2 = magic == _MAGIC
    start = len(_MAGIC) + 8 + (_DIGEST if v2 else 0)
    if len(data) < start:
        raise CorruptFileError("truncated header")
    (length,) = struct.unpack_from("<Q", data, len(_MAGIC))
    if length > min(_MAX_HEADER, len(data) - start):
        raise CorruptFileError("truncated or damaged header")
    header = bytes(data[start : start + length])
    if v2 and xxhash.xxh3_128_digest(header) != bytes(data[start - _DIGEST : start]):
        raise CorruptFileError("header checksum mismatch")
    try:
        parsed: Any = json.loads(header)
        specs = parsed["tensors"] if v2 else parsed
        tensors = tuple(TensorMeta(str(n), str(d), tuple(int(x) for x in sh)) for n, d, sh in specs)
        checksum = bytes.fromhex(parsed["checksum"]) if v2 else b""
        named = parsed.get("update") if v2 else None
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise CorruptFileError(f"malformed header ({exc})") from None
    if update_id is not None and named is not None and named != update_id:
        raise CorruptFileError(f"the file holds update {named!r}, not {update_id!r}")
    body = memoryview(data)[start + length :]
    meta = PayloadMeta(tensors, body.nbytes, checksum)
    try:
        validate_meta(
            meta if v2 else PayloadMeta(tensors, body.nbytes, bytes(_DIGEST)), max_bytes=1 << 62
        )
    except PayloadError as exc:
        raise CorruptFileError(f"size does not match its header (truncated file?): {exc}") from None
    if v2 and xxhash.xxh3_128_digest(body) != checksum:
        raise CorruptFileError("data checksum mismatch (the file was damaged)")
    return decode(meta, bytearray(body) if copy else body)


def read_npz(path: Path) -> Arrays:
    """Read a user-supplied ``.npz`` of named arrays (never unpickles; order preserved).

    ``OSError`` if it cannot be read; ``ValueError`` saying why if it is not such a file (numpy's
    own message for a text file speaks of pickled data, since it would be tried as a pickle)."""
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic == b"\x93NUMPY":
        raise ValueError("a single .npy array, not an .npz of named arrays (numpy.savez)")
    if magic[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):  # (what numpy.load takes for a zip)
        raise ValueError("not an .npz file (numpy.savez writes one)")
    arrays: Arrays = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            for name in data.files:
                try:
                    array = data[name]
                except ValueError as exc:  # an object array (pickled), or a malformed member
                    raise ValueError(f"array {name!r} cannot be read: {exc}") from None
                if not isinstance(array, np.ndarray):  # (a member that is no .npy: its bytes)
                    raise ValueError(f"member {name!r} of the archive is not a .npy array")
                arrays[name] = array
    except (zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise ValueError(f"damaged .npz file ({exc})") from None
    return arrays


class StateStore:
    """The server's state directory. Methods are synchronous and short; not thread-safe."""

    def __init__(self, state_dir: Path, *, sync_updates: bool = False) -> None:
        self.root = Path(state_dir)
        self.sync_updates = sync_updates
        """Whether each update is fsynced before it is acknowledged (ServerConfig.sync_updates);
        otherwise updates are group-committed with the next version. Versions always are."""
        self._unsynced: set[str] = set()
        """Updates whose files have not been fsynced yet (group commit)."""
        self.updates_saved = 0
        """Update rows :meth:`save_update` began to write (since this store was opened): no
        new update_id can be found while it stays the same."""
        self.models = self.root / "models"
        self.updates = self.root / "updates"
        self._updates_dir = os.fspath(self.updates)
        self._spares: dict[int, list[str]] = {}
        """Files of updates folded into the last version, by size, kept to be overwritten by
        the next round's updates (see :meth:`remove_update_files`)."""
        self._spare_lock = threading.Lock()
        self._spare_ids = itertools.count()
        self._stray: list[str] = []
        """Files of folded or discarded updates that could not be removed (an I/O error):
        tried again by the next :meth:`remove_update_files`, and removed at the next start."""
        self._written: dict[str, tuple[int, weakref.ref[mmap.mmap] | None]] = {}
        """Update files saved by this store: their size and the mapping of their arrays."""
        for d in (self.root, self.models, self.updates):
            d.mkdir(parents=True, exist_ok=True)
        self._lock_fd: int | None = _lock_directory(self.root)
        # Worker threads (asyncio.to_thread) share this connection; the coordinator serialises
        # writes under its lock and SQLite itself runs in serialized threading mode.
        self._db = sqlite3.connect(
            self.root / "state.db", isolation_level=None, check_same_thread=False
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        # No automatic checkpoint: it ran inside whichever insert crossed 1,000 WAL pages,
        # often an update's on the event loop (a copy and two fsyncs: ~15 ms of stall here,
        # three times per 1,000 updates). The coordinator calls :meth:`checkpoint` in a worker
        # thread, off its lock, every few hundred updates and after each published version.
        self._db.execute("PRAGMA wal_autocheckpoint=0")
        self._checkpointer: sqlite3.Connection | None = None
        self._checkpoint_lock = threading.Lock()
        self._synchronous("FULL" if sync_updates else "NORMAL")
        self._db.executescript(_SCHEMA)
        self._remove_orphans()

    def close(self) -> None:
        with self._spare_lock:
            spares, self._spares = self._spares, {}
        for paths in spares.values():
            for spare in paths:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(spare)
        with self._checkpoint_lock:
            if self._checkpointer is not None:
                self._checkpointer.close()
                self._checkpointer = None
        self._db.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    # -- meta ---------------------------------------------------------------------------------
    def get_meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def set_meta(self, key: str, value: str) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    # -- global model versions ----------------------------------------------------------------
    def model_path(self, version: int) -> Path:
        return self.models / f"v{version:08d}.fedrlt"

    def _state_path(self, version: int) -> Path:
        return self.models / f"v{version:08d}.opt.fedrlt"

    def latest_version(self) -> int | None:
        row = self._db.execute("SELECT MAX(version) FROM versions").fetchone()
        return None if row is None or row[0] is None else int(row[0])

    def load_model(self, version: int) -> Arrays:
        return read_tensors(self.model_path(version))

    def load_strategy_state(self, version: int) -> Arrays:
        return self.read_strategy_state(version).arrays

    def read_strategy_state(self, version: int) -> SavedState:
        """Version ``version``'s strategy state. Raises ``OSError`` or ``CorruptFileError``
        (a ``ValueError``) for a missing or damaged file; nothing else."""
        row = self._db.execute(
            "SELECT has_state FROM versions WHERE version = ?", (version,)
        ).fetchone()
        if row is None or not row[0]:
            return SavedState(arrays={}, written_by=None)
        path = self._state_path(version)
        arrays = read_tensors(path)
        record = arrays.pop(_WRITTEN_BY, None)
        if record is None:
            return SavedState(arrays=arrays, written_by=None)
        try:
            written_by = json.loads(record.tobytes())
            if not isinstance(written_by, dict):
                raise TypeError(type(written_by).__name__)
        except (ValueError, TypeError) as exc:  # (passed its checksum: written so by a bug)
            raise CorruptFileError(f"{path}: malformed {_WRITTEN_BY} ({exc})") from None
        return SavedState(arrays=arrays, written_by=written_by)

    def commit_version(
        self,
        version: int,
        arrays: Mapping[str, npt.NDArray[np.generic]],
        *,
        round_number: int,
        applied: Iterable[str] = (),
        strategy_state: Mapping[str, npt.NDArray[np.generic]] | None = None,
        strategy_record: Mapping[str, Any] | None = None,
        meta: Mapping[str, str] | None = None,
        missed: Iterable[tuple[str, int]] = (),
        remove_applied: bool = True,
    ) -> None:
        """Persist a new global version and mark the updates folded into it, atomically
        (``meta`` entries and the ``missed`` rows, (client id, round) of the clients whose
        update missed the round, are written in the same transaction; a ``strategy_state`` is
        stored with ``strategy_record``, JSON saying which strategy wrote it, read back by
        :meth:`read_strategy_state`). Their files are removed then, or with
        ``remove_applied=False`` left to :meth:`remove_update_files` (a crash before that
        leaves them to the next start's cleanup).

        Once the transaction has committed nothing here raises for the removal of files (it
        logs what it left); an exception raised after the COMMIT (the ``synchronous`` reset)
        still propagates, and the caller finds the version committed by
        :meth:`latest_version`."""
        latest = self.latest_version()
        if latest is not None and version <= latest:
            raise ValueError(f"version {version} would not advance past {latest}")
        write_tensors_atomic(self.model_path(version), arrays)
        if strategy_state:
            record = {} if strategy_record is None else {_WRITTEN_BY: _json_array(strategy_record)}
            write_tensors_atomic(self._state_path(version), {**strategy_state, **record})
        applied = list(applied)
        self._sync_update_files(self._unsynced - set(applied))
        transaction = self._transaction(durable=True)
        try:
            with transaction:
                self._db.execute(
                    "INSERT INTO versions VALUES (?, ?, ?, ?, ?)",
                    (version, round_number, time.time(), len(applied), int(bool(strategy_state))),
                )
                self._db.executemany(
                    "UPDATE updates SET applied_version = ? WHERE update_id = ?",
                    [(version, u) for u in applied],
                )
                self._db.executemany("INSERT OR IGNORE INTO missed VALUES (?, ?)", missed)
                for key, value in (meta or {}).items():
                    self.set_meta(key, value)
        finally:
            if transaction.committed:  # (also if what followed the COMMIT raised)
                self._unsynced.clear()
                if remove_applied:
                    self.remove_update_files(applied)

    def checkpoint(self) -> None:
        """Copy the WAL's committed pages into the database file (what SQLite's automatic
        checkpoint did, turned off here), which keeps the WAL to what was written since the
        last call; durability does not depend on it. It uses a connection of its own, so it
        may run in any thread while the store's other methods run in another: a passive
        checkpoint waits for no writer, and copies what it can."""
        with self._checkpoint_lock:
            if self._checkpointer is None:
                self._checkpointer = sqlite3.connect(
                    self.root / "state.db", isolation_level=None, check_same_thread=False
                )
            self._checkpointer.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()

    def remove_update_files(self, update_ids: Iterable[str]) -> None:
        """Retire the files of updates already folded into a committed version (touches no
        database row: safe beside the store's other calls, from a worker thread too).

        A file this store wrote, whose arrays are no longer mapped anywhere, is renamed to a
        spare (``updates/.spare.N.tmp``) that the next update of the same file size
        overwrites in place (:meth:`open_update`): its disk blocks and page cache stay
        allocated, which makes a 4 MB update's file ~3x cheaper to write and a 133 kB one's
        ~2x. The spares this call finds unused since the previous one are deleted, so the
        spares never hold more than one version's updates. A restart deletes them (they are
        temporary files).

        Never raises for a file: one it cannot rename or delete (an I/O error) is logged
        (``update_files_not_removed``), tried again by the next call and deleted at the next
        start (no pending update's row refers to it)."""
        with self._spare_lock:
            stray, self._stray = self._stray, []
        failed: list[tuple[str, OSError]] = []
        for path in stray:
            _unlink(path, failed)
        recycled: dict[int, list[str]] = {}
        for update_id in update_ids:
            path = self._update_file(update_id)
            size, mapping = self._written.pop(update_id, (-1, None))
            if size < 0 or (mapping is not None and mapping() is not None):
                _unlink(path, failed)  # (not ours, or still mapped: overwriting it would show)
                continue
            spare = f"{self._updates_dir}/.spare.{next(self._spare_ids)}.tmp"
            try:
                os.replace(path, spare)
            except FileNotFoundError:
                continue
            except OSError as exc:
                failed.append((path, exc))
                continue
            recycled.setdefault(size, []).append(spare)
        with self._spare_lock:
            unused, self._spares = self._spares, recycled
        for paths in unused.values():
            for spare in paths:
                _unlink(spare, failed)
        self._keep_stray(failed)

    def _keep_stray(self, failed: list[tuple[str, OSError]], *, retry: bool = True) -> None:
        """Log the files that could not be removed; ``retry``: remember them for the next
        :meth:`remove_update_files` (only files of updates never saved again: folded or
        discarded ones, whose rows stay)."""
        if not failed:
            return
        if retry:
            with self._spare_lock:
                self._stray.extend(path for path, _ in failed)
        path, exc = failed[0]
        log_event(
            log,
            "update_files_not_removed",
            level=logging.WARNING,
            files=len(failed),
            first=os.path.basename(path),
            error=f"{type(exc).__name__}: {exc}",
            note="left in updates/, removed at the next start"
            + (" or with the next version" if retry else ""),
        )

    def _sync_update_files(self, update_ids: Iterable[str]) -> None:
        """fsync the files of accepted updates that were written without (group commit)."""
        synced = False
        for update_id in update_ids:
            path = self._update_path(update_id)
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:  # discarded or forgotten meanwhile
                continue
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            synced = True
        if synced:
            fsync_dir(self.updates)

    def kept_versions(self) -> list[int]:
        """Versions whose model file is still on disk, newest first."""
        rows = self._db.execute("SELECT version FROM versions ORDER BY version DESC").fetchall()
        return [int(r[0]) for r in rows if self.model_path(int(r[0])).exists()]

    def forget_version(self, version: int) -> None:
        """Delete a (quarantined) version's row: a site, whose versions are its upstream's,
        can then commit the upstream's version under that number again."""
        self._db.execute("DELETE FROM versions WHERE version = ?", (version,))

    def quarantine(self, version: int) -> Path:
        """Move a damaged version's files to ``corrupt/`` (kept for inspection, never read)."""
        target = self.root / "corrupt"
        target.mkdir(exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S")
        for path in (self.model_path(version), self._state_path(version)):
            if path.exists():
                path.replace(target / f"{path.name}.{stamp}")
        return target

    def prune_models(self, keep_from: int) -> None:
        """Delete tensor files of versions older than ``keep_from`` (rows stay, for history).

        A file that cannot be deleted does not stop the others; the first such error is
        raised at the end (the files stay for the next call, which looks for every old one)."""
        error: OSError | None = None
        for path in self.models.glob("v*.fedrlt"):
            stem = path.name.split(".")[0]
            if stem[1:].isdigit() and int(stem[1:]) < keep_from:
                try:
                    path.unlink(missing_ok=True)
                except OSError as exc:
                    error = error or exc
        if error is not None:
            raise error

    # -- clients ------------------------------------------------------------------------------
    def upsert_client(self, client_id: str, capabilities: Mapping[str, str]) -> bool:
        """Register or re-activate a client; returns True if it was known before."""
        now = time.time()
        caps = json.dumps(dict(capabilities), sort_keys=True)
        with self._transaction():
            known = self._db.execute(
                "SELECT 1 FROM clients WHERE client_id = ?", (client_id,)
            ).fetchone()
            if known:
                self._db.execute(
                    "UPDATE clients SET capabilities = ?, last_seen = ?, active = 1 "
                    "WHERE client_id = ?",
                    (caps, now, client_id),
                )
            else:
                self._db.execute(
                    "INSERT INTO clients VALUES (?, ?, ?, ?, 1)", (client_id, caps, now, now)
                )
        return known is not None

    def deactivate_client(self, client_id: str) -> None:
        self._db.execute("UPDATE clients SET active = 0 WHERE client_id = ?", (client_id,))

    def touch_clients(self, seen: Mapping[str, float]) -> None:
        """Record when each client was last heard from (Unix seconds), in one transaction."""
        with self._transaction():
            self._db.executemany(
                "UPDATE clients SET last_seen = ? WHERE client_id = ?",
                [(when, cid) for cid, when in seen.items()],
            )

    def clients(self) -> list[ClientRecord]:
        rows = self._db.execute("SELECT * FROM clients ORDER BY client_id").fetchall()
        return [
            ClientRecord(
                client_id=r[0],
                capabilities=json.loads(r[1]),
                joined=r[2],
                last_seen=r[3],
                active=bool(r[4]),
            )
            for r in rows
        ]

    # -- updates ------------------------------------------------------------------------------
    def _update_path(self, update_id: str) -> Path:
        return self.updates / f"{update_id}.fedrlt"

    def _update_file(self, update_id: str) -> str:
        """:meth:`_update_path` as a string, for the per-update hot path."""
        return f"{self._updates_dir}/{update_id}.fedrlt"

    def open_update(self, update_id: str, meta: PayloadMeta) -> TensorFileWriter:
        """A writer for update ``update_id``'s file, to fill while its chunks arrive; pass it
        to :meth:`save_update` (or ``abort()`` it if the update is refused)."""
        header = _file_header(meta, update_id)
        size = len(header) + meta.total_bytes
        with self._spare_lock:
            spares = self._spares.get(size)
            spare = spares.pop() if spares else None
        path = self._update_file(update_id)
        if spare is not None:
            try:
                return TensorFileWriter(
                    path, meta, sync=self.sync_updates, header=header, reuse=spare
                )
            except FileNotFoundError:  # (removed meanwhile, by hand or by close: a new file)
                pass
        return TensorFileWriter(path, meta, sync=self.sync_updates, header=header)

    def save_update(
        self,
        record: UpdateRecord,
        arrays: Mapping[str, npt.NDArray[np.generic]],
        written: TensorFileWriter | None = None,
    ) -> None:
        """Persist an accepted update; once this returns it survives any crash.

        ``written`` is the update's file, already filled with exactly ``arrays`` (streamed
        during the upload); it is committed instead of writing ``arrays`` again."""
        self.updates_saved += 1
        path = self._update_file(record.update_id)
        if written is None:
            write_tensors_atomic(Path(path), arrays, sync=self.sync_updates)
        else:
            if written._final != path:
                raise ValueError(f"writer for {written.path} passed for update {path}")
            written.commit()
            self._written[record.update_id] = (written.expected, written.mapping)
        if not self.sync_updates:
            self._unsynced.add(record.update_id)
        try:
            self._db.execute(
                "INSERT INTO updates VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
                (
                    record.update_id,
                    record.client_id,
                    record.round,
                    record.base_version,
                    record.num_samples,
                    json.dumps(record.metrics, sort_keys=True),
                    record.received,
                ),
            )
        except Exception:
            # the file is in place but no row refers to it (a full disk): remove it, unless a
            # row of that update exists already (the file is that update's then)
            try:
                exists = self.find_update(record.update_id) is not None
            except sqlite3.Error:
                exists = False
            if not exists:
                self._unsynced.discard(record.update_id)
                self._written.pop(record.update_id, None)
                # (not retried if it stays: the update, sent again, may be saved under it)
                self._keep_stray(_unlink(path, []), retry=False)
            raise

    def find_update(self, update_id: str) -> UpdateRecord | None:
        row = self._db.execute("SELECT * FROM updates WHERE update_id = ?", (update_id,)).fetchone()
        return None if row is None else self._record(row)

    def pending_updates(self) -> list[UpdateRecord]:
        rows = self._db.execute(
            "SELECT * FROM updates WHERE applied_version IS NULL ORDER BY received, update_id"
        ).fetchall()
        return [self._record(r) for r in rows]

    def load_update(self, record: UpdateRecord) -> Arrays:
        return read_tensors(self._update_path(record.update_id), update_id=record.update_id)

    def map_update(self, record: UpdateRecord) -> Arrays:
        """:meth:`load_update`, the arrays mapped read-only from the file (no copy in memory;
        see :func:`map_tensors`). While any of them lives, :meth:`remove_update_files` does
        not recycle the file as a spare (an overwrite would show through the mapping)."""
        update_id = record.update_id
        path = self._update_path(update_id)
        size, ref = self._written.get(update_id, (-1, None))
        live = ref() if ref is not None else None
        if live is not None:  # (still mapped since its upload: one mapping to track)
            return _parse_mapped(path, live, update_id)
        arrays, mapped = map_tensors(path, update_id=update_id)
        if size >= 0 and mapped is not None:
            self._written[update_id] = (size, weakref.ref(mapped))
        return arrays

    def discard_updates(self, update_ids: Iterable[str]) -> None:
        """Drop pending updates that can no longer be used (marked applied to version -1).

        The marks are durable when this returns, under group commit too (a revoked robot's
        update must not come back as pending after a power cut: its file may well have
        reached the disk). Their files are removed after; one that cannot be is logged and
        left to :meth:`remove_update_files` and the next start."""
        ids = list(update_ids)
        if not ids:
            return
        with self._transaction(durable=True):
            self._db.executemany(
                "UPDATE updates SET applied_version = -1 WHERE update_id = ?", [(u,) for u in ids]
            )
        failed: list[tuple[str, OSError]] = []
        for update_id in ids:
            self._written.pop(update_id, None)
            self._unsynced.discard(update_id)
            _unlink(self._update_file(update_id), failed)
        self._keep_stray(failed)

    def forget_update(self, update_id: str) -> None:
        """Delete an update's row and file, as if it had never arrived (a lost file: the same
        update sent again is then accepted, not answered as a duplicate)."""
        self._db.execute("DELETE FROM updates WHERE update_id = ?", (update_id,))
        self._written.pop(update_id, None)
        self._update_path(update_id).unlink(missing_ok=True)

    # -- missed rounds ------------------------------------------------------------------------
    def missed_rounds(self, client_id: str) -> list[int]:
        rows = self._db.execute(
            "SELECT round FROM missed WHERE client_id = ? ORDER BY round", (client_id,)
        ).fetchall()
        return [int(r[0]) for r in rows]

    # -- internals ----------------------------------------------------------------------------
    @staticmethod
    def _record(row: tuple[object, ...]) -> UpdateRecord:
        applied = row[7]
        return UpdateRecord(
            update_id=str(row[0]),
            client_id=str(row[1]),
            round=int(row[2]),  # type: ignore[call-overload]
            base_version=int(row[3]),  # type: ignore[call-overload]
            num_samples=int(row[4]),  # type: ignore[call-overload]
            metrics=json.loads(str(row[5])),
            received=float(row[6]),  # type: ignore[arg-type]
            applied_version=None if applied is None else int(applied),  # type: ignore[call-overload]
        )

    def _transaction(self, *, durable: bool = False) -> _Transaction:
        """One transaction; ``durable``: synced to disk at its commit even under group commit
        (the WAL's fsync then covers every transaction committed before it as well)."""
        switch = durable and not self.sync_updates
        return _Transaction(self._db, self._synchronous if switch else None)

    def _synchronous(self, level: str) -> None:
        self._db.execute(f"PRAGMA synchronous={level}")

    def _remove_orphans(self) -> None:
        """Delete temp files and tensor files no committed row refers to (crash leftovers)."""
        for tmp in [*self.models.glob(".*.tmp"), *self.updates.glob(".*.tmp")]:
            tmp.unlink(missing_ok=True)
        versions = {int(r[0]) for r in self._db.execute("SELECT version FROM versions")}
        for path in self.models.glob("v*.fedrlt"):
            stem = path.name.split(".")[0]
            if stem[1:].isdigit() and int(stem[1:]) not in versions:
                path.unlink(missing_ok=True)
        pending = {u.update_id for u in self.pending_updates()}
        for path in self.updates.glob("*.fedrlt"):
            if path.stem not in pending:
                path.unlink(missing_ok=True)


def _json_array(value: Mapping[str, Any]) -> npt.NDArray[np.uint8]:
    return np.frombuffer(json.dumps(value, sort_keys=True).encode(), dtype=np.uint8)


def _unlink(path: str, failed: list[tuple[str, OSError]]) -> list[tuple[str, OSError]]:
    """Delete ``path`` (gone already is fine); a refusal is appended to ``failed``."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError as exc:
        failed.append((path, exc))
    return failed


def _lock_directory(root: Path) -> int:
    """Take the state directory's lock (held until the descriptor is closed) or fail clearly.

    ``flock`` is released by the kernel when the process dies, SIGKILL included, so a crashed
    server never leaves a stale lock."""
    fd = os.open(root / "LOCK", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise StateDirLockedError(
            f"state directory {root} is in use by another fedserver (pid {holder}); "
            "stop it first, or give this one another --state-dir"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


class _Transaction:
    """``with`` block = one SQLite transaction (BEGIN IMMEDIATE ... COMMIT / ROLLBACK)."""

    def __init__(
        self, db: sqlite3.Connection, synchronous: Callable[[str], None] | None = None
    ) -> None:
        self._db = db
        self._synchronous = synchronous
        """Set: the transaction runs with ``synchronous=FULL``, then back to ``NORMAL``."""
        self.committed = False
        """The COMMIT succeeded (an error raised by what follows it does not undo that)."""

    def __enter__(self) -> None:
        if self._synchronous is not None:
            self._synchronous("FULL")  # (a pragma that cannot change inside a transaction)
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            self._db.execute("COMMIT" if exc_type is None else "ROLLBACK")
            self.committed = exc_type is None
        finally:
            if self._synchronous is not None:
                self._synchronous("NORMAL")
