"""Round lifecycle and update handling: the server's domain logic, free of gRPC.

Versions: the initial model is version 0; every aggregation publishes the next version; the run
is complete after ``rounds`` aggregations. In synchronous mode round ``r`` is the round that
builds version ``r`` from version ``r - 1``: it closes when every active client has reported, or
after its deadline once at least ``min_clients`` have. A client whose update misses its round is
told (its late upload gets a ``StaleUpdateError``; the status lists its missed rounds) and takes
part in the next round. In asynchronous mode the strategy is called whenever ``buffer_size``
updates wait, and each update's staleness is the number of versions published since its base.

All state changes happen under one asyncio lock and are persisted before they are acknowledged
(see ``fedserver.store``); slow numpy and disk work runs in a worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt

from fedrl.codec import PayloadMeta, prepare
from fedrl.ids import ID_RULE, is_valid_id
from fedserver.config import ServerConfig
from fedserver.errors import (
    DuplicateUpdateError,
    InvalidUpdateError,
    OutOfOrderError,
    PayloadTooLargeError,
    RunCompleteError,
    StaleUpdateError,
    UnknownClientError,
)
from fedserver.logfmt import log_event
from fedserver.metrics import Metrics
from fedserver.store import Arrays, StateStore, TensorFileWriter, UpdateRecord
from fedserver.strategies import AggregationError, ClientUpdate, Strategy, clip_update_norm
from fedserver.tracking import round_figures

log = logging.getLogger("fedserver")

_BASES_IN_MEMORY = 4


@dataclass(frozen=True)
class ModelSnapshot:
    """A published global version, prepared once for streaming to any number of clients."""

    version: int
    round: int
    meta: PayloadMeta
    views: list[memoryview]
    run_complete: bool


@dataclass(frozen=True, kw_only=True)
class UpdateHeader:
    """The domain form of an upload's header (the transport builds it from the wire)."""

    client_id: str
    update_id: str
    kind: Literal["trained", "initial"]
    base_version: int
    num_samples: int
    metrics: Mapping[str, float]
    meta: PayloadMeta


@dataclass(frozen=True)
class UploadResult:
    round: int
    global_version: int
    duplicate: bool
    message: str


@dataclass(frozen=True)
class JoinResult:
    global_version: int
    rejoined: bool


@dataclass(frozen=True)
class Status:
    global_version: int
    round: int
    state: Literal["waiting_for_model", "open", "complete"]
    registered_clients: int
    pending_updates: int
    seconds_to_deadline: float
    rounds_total: int
    registered: bool = False
    reported_this_round: bool = False
    missed_rounds: list[int] = field(default_factory=list)


@dataclass
class _Pending:
    """An accepted update waiting for aggregation (its delta is computed only then)."""

    record: UpdateRecord
    weights: list[npt.NDArray[np.floating]]


class Coordinator:
    """Owns the global model, the registry of clients and the open round."""

    def __init__(
        self,
        config: ServerConfig,
        strategy: Strategy,
        store: StateStore,
        *,
        metrics: Metrics | None = None,
    ) -> None:
        self.config = config
        self.strategy = strategy
        self.store = store
        self.metrics = metrics
        self._lock = asyncio.Lock()
        self._changed = asyncio.Condition()
        self._version = -1
        self._names: list[str] = []
        self._weights: list[npt.NDArray[np.floating]] = []
        self._signature: tuple[tuple[str, str, tuple[int, ...]], ...] = ()
        self._snapshot: ModelSnapshot | None = None
        self._bases: dict[int, list[npt.NDArray[np.floating]]] = {}
        self._pending: list[_Pending] = []
        self._active: set[str] = set()
        self._missed: dict[str, list[int]] = {}
        self._round_opened = time.monotonic()
        self._deadline_warned = False
        self._timer: asyncio.Task[None] | None = None
        self._round_figures: dict[str, Any] = {}  # of the last batch: the "aggregated" event
        # Base versions an accepted update may be built on must stay loadable.
        staleness = strategy.max_staleness if strategy.max_staleness is not None else 62
        self._keep = max(config.keep_versions, staleness + 2)

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def synchronous(self) -> bool:
        return self.strategy.synchronous

    @property
    def version(self) -> int:
        return self._version

    @property
    def run_complete(self) -> bool:
        return self._version >= self.config.rounds

    @property
    def round(self) -> int:
        """The open synchronous round (builds version ``round``); 0 in async or before v0."""
        if not self.synchronous or self._version < 0:
            return 0
        return min(self._version + 1, self.config.rounds)

    async def start(self) -> None:
        """Load the durable state (or the initial model) and start the deadline timer."""
        async with self._lock:
            await asyncio.to_thread(self._load_state)
            await self._maybe_aggregate()
        self._timer = asyncio.create_task(self._deadline_loop(), name="round-deadline")

    async def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._timer
            self._timer = None
        async with self._changed:
            self._changed.notify_all()

    def _load_state(self) -> None:
        latest = self.store.latest_version()
        if latest is None and self.config.initial_model is not None:
            from fedserver.store import read_npz

            arrays = read_npz(self.config.initial_model)
            self._check_initial(arrays)
            self.store.commit_version(0, arrays, round_number=0)
            latest = 0
            log_event(log, "initial_model", source=str(self.config.initial_model))
        if latest is not None:
            arrays = self.store.load_model(latest)
            self._install(latest, arrays)
            state = self.store.load_strategy_state(latest)
            self.strategy.load_state_dict(cast("dict[str, npt.NDArray[np.floating]]", state))
        clients = self.store.clients()
        self._active = {c.client_id for c in clients if c.active}
        self._missed = {c.client_id: self.store.missed_rounds(c.client_id) for c in clients}
        for record in self.store.pending_updates():
            try:
                self._base_weights(record.base_version)  # its base must still be loadable
            except StaleUpdateError:
                self.store.discard_updates([record.update_id])
                continue
            try:
                arrays = self.store.load_update(record)
            except (OSError, ValueError) as exc:  # possible after a power cut, sync_updates off
                log_event(
                    log,
                    "update_lost",
                    level=logging.WARNING,
                    update=record.update_id,
                    client=record.client_id,
                    error=str(exc),
                )
                self.store.forget_update(record.update_id)
                continue
            self._pending.append(_Pending(record, self._ordered(arrays)))
        self._round_opened = time.monotonic()
        log_event(
            log,
            "state_loaded",
            version=self._version,
            round=self.round,
            clients=len(self._active),
            pending=len(self._pending),
            state_dir=str(self.store.root),
        )

    # -- client calls -------------------------------------------------------------------------
    async def join(self, client_id: str, capabilities: Mapping[str, str]) -> JoinResult:
        _check_id("client_id", client_id)
        async with self._lock:
            rejoined = await asyncio.to_thread(self.store.upsert_client, client_id, capabilities)
            self._active.add(client_id)
            self._missed.setdefault(client_id, [])
            self._gauge_clients()
        caps: dict[str, Any] = {f"cap_{k}": v for k, v in capabilities.items()}
        log_event(
            log, "client_joined", client=client_id, rejoined=rejoined, version=self._version, **caps
        )
        return JoinResult(self._version, rejoined)

    async def leave(self, client_id: str, reason: str) -> None:
        async with self._lock:
            self._require_client(client_id)
            await asyncio.to_thread(self.store.deactivate_client, client_id)
            self._active.discard(client_id)
            self._gauge_clients()
            log_event(log, "client_left", client=client_id, reason=reason or "-")
            await self._maybe_aggregate()

    async def wait_for_version(self, after_version: int, timeout: float) -> ModelSnapshot | None:
        """The current snapshot once its version exceeds ``after_version`` (None on timeout)."""
        timeout = min(max(timeout, 0.0), self.config.max_wait)

        def ready() -> bool:
            return self._snapshot is not None and (
                self._snapshot.version > after_version or self.run_complete
            )

        if ready():
            return self._snapshot
        async with self._changed:
            try:
                await asyncio.wait_for(self._changed.wait_for(ready), timeout)
            except TimeoutError:
                return None
        return self._snapshot

    def check_header(self, header: UpdateHeader) -> UploadResult | None:
        """Early checks before the data is received; returns the old result for a retry."""
        _check_id("client_id", header.client_id)
        _check_id("update_id", header.update_id)
        if header.meta.total_bytes > self.config.max_upload_bytes:
            raise PayloadTooLargeError(
                f"update of {header.meta.total_bytes} bytes exceeds this server's limit of "
                f"{self.config.max_upload_bytes} bytes (max_upload_mb)"
            )
        previous = self.store.find_update(header.update_id)
        if previous is not None:
            return self._duplicate_result(previous)
        self._require_client(header.client_id)
        if header.kind == "trained":
            self._check_trained_header(header)
        elif self._version >= 0:
            raise OutOfOrderError(
                f"a global model already exists (version {self._version}); download it "
                "instead of uploading an initial model"
            )
        return None

    def open_update_file(self, header: UpdateHeader) -> TensorFileWriter | None:
        """Where a trained update's bytes can be written while they arrive (see
        :meth:`submit`); None for an initial model. Call after :meth:`check_header`."""
        if header.kind != "trained":
            return None
        return self.store.open_update(header.update_id, header.meta)

    async def submit(
        self, header: UpdateHeader, arrays: Arrays, written: TensorFileWriter | None = None
    ) -> UploadResult:
        """Validate, persist and take in one update; aggregate if that completes a batch.

        ``written``, from :meth:`open_update_file`, holds the upload's bytes already; it is
        committed if the update is accepted as sent. The caller aborts it in every case (a
        no-op after commit), so a refused update leaves no file behind."""
        async with self._lock:
            early = self.check_header(header)
            if early is not None:
                return early
            if header.kind == "initial":
                return await self._submit_initial(header, arrays)
            pending = await asyncio.to_thread(self._accept, header, arrays, written)
            self._pending.append(pending)
            record = pending.record
            if self.metrics:
                self.metrics.update_accepted(header.meta.total_bytes)
            metrics: dict[str, Any] = {f"m_{k}": v for k, v in header.metrics.items()}
            log_event(
                log,
                "update_accepted",
                client=header.client_id,
                round=record.round,
                base=header.base_version,
                staleness=self._version - header.base_version,
                samples=header.num_samples,
                bytes=header.meta.total_bytes,
                pending=len(self._pending),
                **metrics,
            )
            await self._maybe_aggregate()
            return UploadResult(record.round, self._version, False, "accepted")

    def status(self, client_id: str = "") -> Status:
        state: Literal["waiting_for_model", "open", "complete"] = (
            "waiting_for_model"
            if self._version < 0
            else "complete"
            if self.run_complete
            else "open"
        )
        remaining = self._round_opened + self.config.round_deadline - time.monotonic()
        return Status(
            global_version=self._version,
            round=self.round,
            state=state,
            registered_clients=len(self._active),
            pending_updates=len(self._pending),
            seconds_to_deadline=remaining if self.synchronous else math.inf,
            rounds_total=self.config.rounds,
            registered=client_id in self._active,
            reported_this_round=any(p.record.client_id == client_id for p in self._pending),
            missed_rounds=list(self._missed.get(client_id, [])),
        )

    # -- validation ---------------------------------------------------------------------------
    def _require_client(self, client_id: str) -> None:
        if client_id not in self._active:
            raise UnknownClientError(
                f"client {client_id!r} is not registered (never joined, or left): call Join first"
            )

    def _check_trained_header(self, header: UpdateHeader) -> None:
        if self.run_complete:
            raise RunCompleteError(
                f"the run is complete (version {self._version} of {self.config.rounds}); "
                "download the final model"
            )
        if self._version < 0:
            raise OutOfOrderError(
                "no global model exists yet: upload an initial model (kind INITIAL) or wait"
            )
        base = header.base_version
        if base > self._version:
            raise OutOfOrderError(
                f"base version {base} is newer than the global model (version {self._version})"
            )
        staleness = self._version - base
        if self.synchronous and staleness > 0:
            missed = base + 1
            raise StaleUpdateError(
                f"round {missed} closed without this update (it was built on version {base}); "
                f"the global model is now version {self._version}: download it and train again"
            )
        if not self.strategy.accepts_staleness(staleness):
            raise StaleUpdateError(
                f"update is {staleness} versions stale (base {base}, global {self._version}); "
                f"strategy {self.config.strategy!r} accepts at most {self.strategy.max_staleness}"
            )
        for p in self._pending:
            if p.record.client_id == header.client_id and (
                self.synchronous or p.record.base_version == base
            ):
                what = f"round {self.round}" if self.synchronous else f"base version {base}"
                raise DuplicateUpdateError(
                    f"client {header.client_id!r} already submitted an update for {what}"
                )
        if header.meta.signature() != self._signature:
            raise InvalidUpdateError(_signature_mismatch(self._signature, header.meta))

    def _check_initial(self, arrays: Arrays) -> None:
        for name, array in arrays.items():
            if array.dtype.kind != "f":
                raise InvalidUpdateError(
                    f"tensor {name!r} has dtype {array.dtype}: model tensors must be floating point"
                )
            if not np.isfinite(array).all():
                raise InvalidUpdateError(f"tensor {name!r} contains NaN or Inf")

    def _accept(
        self, header: UpdateHeader, arrays: Arrays, written: TensorFileWriter | None
    ) -> _Pending:
        """Worker-thread part of submit: finiteness, delta, clipping, persistence."""
        weights = self._ordered(arrays)
        for name, w in zip(self._names, weights, strict=True):
            if not _all_finite(w):
                raise InvalidUpdateError(f"tensor {name!r} contains NaN or Inf; update rejected")
        base = self._base_weights(header.base_version)  # raises if no longer kept
        if self.config.clip_norm is not None:
            delta = [w - b for w, b in zip(weights, base, strict=True)]
            clipped = clip_update_norm(delta, self.config.clip_norm)
            if any(c is not d for c, d in zip(clipped, delta, strict=True)):
                weights = [(b + d).astype(b.dtype) for b, d in zip(base, clipped, strict=True)]
                if written is not None:  # the streamed file holds the unclipped upload
                    written.abort()
                    written = None
        record = UpdateRecord(
            update_id=header.update_id,
            client_id=header.client_id,
            round=self.round,
            base_version=header.base_version,
            num_samples=header.num_samples,
            metrics=dict(header.metrics),
            received=time.time(),
        )
        self.store.save_update(record, dict(zip(self._names, weights, strict=True)), written)
        return _Pending(record, weights)

    async def _submit_initial(self, header: UpdateHeader, arrays: Arrays) -> UploadResult:
        self._check_initial(arrays)
        record = UpdateRecord(
            update_id=header.update_id,
            client_id=header.client_id,
            round=0,
            base_version=-1,
            num_samples=header.num_samples,
            metrics=dict(header.metrics),
            received=time.time(),
        )

        def persist() -> None:
            self.store.save_update(record, arrays)
            self.store.commit_version(0, arrays, round_number=0, applied=[record.update_id])

        await asyncio.to_thread(persist)
        self._install(0, arrays)
        self._round_opened = time.monotonic()
        log_event(
            log,
            "initial_model",
            source=f"client:{header.client_id}",
            tensors=len(arrays),
            bytes=header.meta.total_bytes,
        )
        await self._publish()
        return UploadResult(self.round, 0, False, "initial model accepted as version 0")

    def _duplicate_result(self, previous: UpdateRecord) -> UploadResult:
        applied = previous.applied_version
        note = "already accepted" if applied != -1 else "already received, but discarded"
        return UploadResult(
            previous.round, self._version, True, f"update {note}; not counted again"
        )

    # -- aggregation --------------------------------------------------------------------------
    def _ready(self) -> bool:
        if self._version < 0 or self.run_complete or not self._pending:
            return False
        if not self.synchronous:
            return len(self._pending) >= self.strategy.buffer_size
        reported = {p.record.client_id for p in self._pending}
        if len(reported) < self.config.min_clients:
            return False
        overdue = time.monotonic() >= self._round_opened + self.config.round_deadline
        return overdue or self._active <= reported

    async def _maybe_aggregate(self) -> None:
        if not self._ready():
            return
        batch, self._pending = self._pending, []
        started = time.perf_counter()
        weights, error = await asyncio.to_thread(self._aggregate, batch)
        new_version = self._version + 1
        state = self.strategy.state_dict()
        reported = {p.record.client_id for p in batch}
        missed = sorted(self._active - reported) if self.synchronous else []
        arrays = dict(zip(self._names, weights, strict=True))

        def persist() -> None:
            self.store.commit_version(
                new_version,
                arrays,
                round_number=self.round,
                applied=[p.record.update_id for p in batch],
                strategy_state=state,
            )
            if missed:
                self.store.record_missed(self.round, missed)
            self.store.prune_models(new_version - self._keep + 1)

        await asyncio.to_thread(persist)
        closed_round = self.round
        for client in missed:
            self._missed.setdefault(client, []).append(closed_round)
        self._install(new_version, arrays)
        self._round_opened = time.monotonic()
        self._deadline_warned = False
        elapsed = time.perf_counter() - started
        if self.metrics:
            self.metrics.version_published(new_version, elapsed)
        log_event(
            log,
            "aggregated",
            version=new_version,
            round=closed_round if self.synchronous else 0,
            strategy=self.config.strategy,
            updates=len(batch),
            reported=",".join(sorted(reported)),
            missed=",".join(missed) or "-",
            seconds=round(elapsed, 4),
            error=error or "-",
            complete=self.run_complete,
            **self._round_figures,  # update norms and staleness (fedserver.tracking reads them)
        )
        await self._publish()

    def _aggregate(self, batch: list[_Pending]) -> tuple[list[npt.NDArray[np.floating]], str]:
        """Run the strategy; on failure keep the global weights and return the reason."""
        try:
            updates = [self._client_update(p.record, p.weights) for p in batch]
            self._round_figures = round_figures(updates)
            result = self.strategy.aggregate(self._weights, updates)
        except AggregationError as exc:
            log_event(log, "aggregation_failed", level=logging.ERROR, reason=str(exc))
            return self._weights, str(exc)
        out = [np.asarray(r, dtype=g.dtype) for r, g in zip(result, self._weights, strict=True)]
        if not all(np.isfinite(a).all() for a in out):
            reason = f"strategy {self.config.strategy!r} produced NaN/Inf; model kept"
            log_event(log, "aggregation_failed", level=logging.ERROR, reason=reason)
            return self._weights, reason
        return out, ""

    async def _publish(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    async def _deadline_loop(self) -> None:
        """Close overdue synchronous rounds; wakes at least once a second."""
        while True:
            remaining = self._round_opened + self.config.round_deadline - time.monotonic()
            await asyncio.sleep(min(max(remaining, 0.05), 1.0))
            if not self.synchronous or self._version < 0 or self.run_complete:
                continue
            if time.monotonic() < self._round_opened + self.config.round_deadline:
                continue
            async with self._lock:
                reported = {p.record.client_id for p in self._pending}
                if len(reported) < self.config.min_clients and not self._deadline_warned:
                    self._deadline_warned = True
                    log_event(
                        log,
                        "deadline_passed",
                        level=logging.WARNING,
                        round=self.round,
                        reported=len(reported),
                        min_clients=self.config.min_clients,
                        note="waiting for min_clients updates",
                    )
                await self._maybe_aggregate()

    # -- helpers ------------------------------------------------------------------------------
    def _install(self, version: int, arrays: Mapping[str, npt.NDArray[Any]]) -> None:
        self._version = version
        self._names = list(arrays)
        self._weights = [np.asarray(a) for a in arrays.values()]
        meta, views = prepare(arrays)
        self._signature = meta.signature()
        self._snapshot = ModelSnapshot(version, self.round, meta, views, self.run_complete)
        self._bases[version] = self._weights
        # A few recent bases stay in memory; older ones are read back from disk when needed.
        for old in [v for v in self._bases if v <= version - _BASES_IN_MEMORY]:
            del self._bases[old]
        if self.metrics:
            self.metrics.set_version(version)

    def _base_weights(self, version: int) -> list[npt.NDArray[np.floating]]:
        if version in self._bases:
            return self._bases[version]
        try:
            arrays = self.store.load_model(version)
        except FileNotFoundError as exc:
            raise StaleUpdateError(
                f"base version {version} is no longer kept by the server; download the latest"
            ) from exc
        self._bases[version] = self._ordered(arrays)
        return self._bases[version]

    def _ordered(self, arrays: Arrays) -> list[npt.NDArray[np.floating]]:
        return [np.asarray(arrays[n]) for n in self._names]

    def _client_update(
        self, record: UpdateRecord, weights: list[npt.NDArray[np.floating]]
    ) -> ClientUpdate:
        base = self._base_weights(record.base_version)
        return ClientUpdate(
            client_id=record.client_id,
            weights=weights,
            delta=[w - b for w, b in zip(weights, base, strict=True)],
            num_samples=record.num_samples,
            staleness=self._version - record.base_version,
        )

    def _gauge_clients(self) -> None:
        if self.metrics:
            self.metrics.set_clients(len(self._active))


def _all_finite(array: npt.NDArray[np.floating]) -> bool:
    """``np.isfinite(array).all()`` without its full-size temporary in the common case: a
    finite sum proves every element finite (NaN and Inf propagate through addition); only a
    non-finite sum, which overflow can also cause, needs the element-wise check."""
    if np.isfinite(np.sum(array)):
        return True
    return bool(np.isfinite(array).all())


def _check_id(what: str, value: str) -> None:
    if not is_valid_id(value):
        raise InvalidUpdateError(f"{what} {value!r} is invalid: use {ID_RULE}")


def _signature_mismatch(
    expected: tuple[tuple[str, str, tuple[int, ...]], ...], meta: PayloadMeta
) -> str:
    want = {name: (dtype, shape) for name, dtype, shape in expected}
    got = {t.name: (t.dtype, t.shape) for t in meta.tensors}
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    if missing or extra:
        return f"tensor names differ from the global model: missing {missing}, unexpected {extra}"
    for name, (dtype, shape) in want.items():
        if got[name] != (dtype, shape):
            return (
                f"tensor {name!r}: expected dtype {dtype} shape {list(shape)}, "
                f"got dtype {got[name][0]} shape {list(got[name][1])}"
            )
    return "tensor order differs from the global model's order " + str([n for n, _, _ in expected])
