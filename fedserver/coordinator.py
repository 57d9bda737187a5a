"""Round lifecycle and update handling: the server's domain logic, free of gRPC.

Versions: the initial model is version 0; every aggregation publishes the next version; the run
is complete after ``rounds`` aggregations. In synchronous mode round ``r`` is the round that
builds version ``r`` from version ``r - 1``: it closes when every active client has reported, or
after its deadline once at least ``min_clients`` have. A client whose update misses its round is
told (its late upload gets a ``StaleUpdateError``; the status lists its missed rounds) and takes
part in the next round. In asynchronous mode the strategy is called whenever ``buffer_size``
updates wait, and each update's staleness is the number of versions published since its base.

All state changes happen under one asyncio lock and are persisted before they are acknowledged
(see ``fedserver.store``); slow numpy and disk work runs in a worker thread. Memory changes only
after the disk did: a commit that fails (disk full, I/O error) leaves memory as it was, the
caller is told ``StorageError`` (UNAVAILABLE: retry), and an aggregation whose commit failed is
retried every second until the disk takes it. An aggregation that fails (the strategy refuses
the batch, or its result is not finite) publishes nothing: the round stays open, with its
updates, until its batch changes (another update arrives, or a robot leaves or expires).

With a mean rule (FedAvg's and FedBuff's default ``aggregator = "mean"``) each accepted update
is folded into a running sum as it arrives and not kept in memory (its file keeps it): a round
holds one copy of the model whatever the number of robots, and closes without a pass over its
updates. The norm bound below is applied at close by a correction term per bounded update.
Robust rules take the whole batch, held in memory up to ``pending_memory_mb`` and mapped from
the files past it; their deltas are computed a column block at a time as the rule reads them
(``fedserver.strategies.lazy``), so their close, too, holds a few models, not n.

Updates are not trusted blindly: ``num_samples`` is capped (``max_num_samples``), and every
delta longer than ``norm_bound`` times the lower median norm of the batch and of the last
``norm_bound_window`` accepted deltas is scaled down to that length before the strategy sees it
(the lower median: a minority of robots, even one of two, cannot move it). The aggregates of
site servers are bounded against their robots' norms only (:meth:`Coordinator._norm_bound`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
import sqlite3
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, cast

import numpy as np
import numpy.typing as npt

from fedrl.codec import PayloadMeta, TensorMeta, prepare, shown, validate_meta
from fedrl.ids import ID_RULE, is_valid_id
from fedserver.config import FileOptionError, ServerConfig, check_sampling_strategy
from fedserver.errors import (
    DuplicateUpdateError,
    InvalidRequestError,
    InvalidUpdateError,
    OutOfOrderError,
    PayloadTooLargeError,
    RunCompleteError,
    StaleUpdateError,
    StorageError,
    UnknownClientError,
)
from fedserver.logfmt import log_event
from fedserver.metrics import Metrics
from fedserver.sampling import Cohort, Sampler, unavailable_reason
from fedserver.store import (
    Arrays,
    SavedState,
    StateStore,
    TensorFileWriter,
    UpdateRecord,
    read_npz,
)
from fedserver.strategies import (
    AggregationError,
    ClientUpdate,
    RunningMean,
    Strategy,
    clip_update_norm,
    global_norm,
)
from fedserver.strategies.lazy import as_arrays, lazy_delta, lazy_sum
from fedserver.tracking import round_figures

if TYPE_CHECKING:
    from fedserver.upstream import Upstream

log = logging.getLogger("fedserver")
T = TypeVar("T")

_BASES_IN_MEMORY = 4
_KEY_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")  # (fullmatch: "$" also matches before "\n")
_MAX_FIELDS = 64
_MAX_REASON = 256
_SEEN_FLUSH = 30.0
"""Seconds between writes of the clients' ``last_seen`` to the database."""
_NORM_HISTORY_KEY = "norm_history"
_COHORT_KEY = "cohort"
"""Meta key of the open round's sampled cohort (written with the version that opens it)."""
_LOGGED_MEMBERS = 64
_COMMIT_RETRY = 0.5
"""Seconds between attempts to commit a version after the disk failed one."""
_REMOVE_INLINE = 64
"""Batches up to this many updates have their files removed with the commit; larger ones
in a worker thread after the lock is released (1,000 unlinks took ~0.4 s on this VM's disk
under load, which held the next round's uploads)."""
_CHECKPOINT_UPDATES = 256
"""Updates saved between two WAL checkpoints within a round (~750 WAL pages: SQLite's own
automatic checkpoint, turned off, ran every 1,000)."""
_INLINE_BYTES = 256 << 10
"""Updates up to this size are checked and stored in the event loop, not a worker thread
(the paper's Q-network is 133 kB: ~0.1 ms of work, less than two thread hops)."""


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
    not_selected: bool = False
    """The open round trains a sampled cohort without this client (it should wait)."""
    cohort_size: int = 0
    """Clients sampled for the open round (0: no sampling)."""


@dataclass(frozen=True, kw_only=True)
class UpstreamRound:
    """What a site's upstream says of its open round (its ``GetStatus``), for the site's round
    on the same version (``fedserver.upstream``)."""

    selected: bool = True
    """False: a sampling upstream left the site out of the round; the site's robots are told
    ``not_selected`` (as a sampling server tells its left-out robots) and it takes no update,
    until the upstream selects it (a place refilled) or publishes its next version."""
    deadline: float | None = None
    """``time.monotonic()`` by which the site's round closes at the latest, so that its
    aggregate reaches the upstream before the upstream's own deadline (None: no limit but the
    site's ``round_deadline``)."""


@dataclass
class _Pending:
    """An accepted update waiting for aggregation (its delta is computed only then)."""

    record: UpdateRecord
    weights: list[npt.NDArray[np.floating]] | None
    """None once spilled: past ``pending_memory_mb`` the update lives in its file only."""
    norm: float
    """Global L2 norm of its delta (after ``clip_norm``)."""
    nbytes: int


@dataclass(frozen=True)
class _Outcome:
    """What one aggregation attempt produced: new weights, or the reason it failed."""

    weights: list[npt.NDArray[np.floating]] | None
    error: str
    norms: list[float] = field(default_factory=list)
    """The batch's delta norms after the bound (remembered for later bounds)."""


def load_initial_model(path: Path) -> Arrays:
    """Read and check an ``initial_model`` file (``--initial-model``): its arrays, or
    ``FileOptionError`` saying what is wrong. The command line calls it before it opens the
    state directory, so a bad file changes nothing and is a configuration error."""
    try:
        arrays = read_npz(path)
    except OSError as exc:
        raise FileOptionError(
            "initial_model", path, f"cannot read it: {exc.strerror or exc}"
        ) from None
    except ValueError as exc:
        raise FileOptionError("initial_model", path, str(exc)) from None
    if not arrays:
        raise FileOptionError("initial_model", path, "the file holds no arrays")
    try:
        _check_model(arrays)
        validate_meta(prepare(arrays)[0], max_bytes=1 << 62)  # (names, shapes: as committed)
    except (InvalidUpdateError, ValueError) as exc:
        raise FileOptionError("initial_model", path, str(exc)) from None
    return arrays


def _check_model(arrays: Arrays) -> None:
    """Every tensor of a model is finite floating point (``InvalidUpdateError``)."""
    for name, array in arrays.items():
        if array.dtype.kind != "f":
            raise InvalidUpdateError(
                f"tensor {name!r} has dtype {array.dtype}: model tensors must be floating point"
            )
        if not np.isfinite(array).all():
            raise InvalidUpdateError(f"tensor {name!r} contains NaN or Inf")


class StrategyStateMismatchError(RuntimeError):
    """The state directory's strategy state belongs to another strategy (the message names
    the version, both strategies and how to proceed); nothing was changed."""


class Coordinator:
    """Owns the global model, the registry of clients and the open round."""

    def __init__(
        self,
        config: ServerConfig,
        strategy: Strategy,
        store: StateStore,
        *,
        metrics: Metrics | None = None,
        initial_model: Arrays | None = None,
    ) -> None:
        self.config = config
        self.strategy = strategy
        self.store = store
        self.metrics = metrics
        self._initial = initial_model
        """``config.initial_model``'s arrays if the caller read them (``load_initial_model``);
        else read when needed: a fresh state directory, or none of its versions intact."""
        self._written_by: dict[str, Any] = {
            "strategy": config.strategy,
            "params": {k: str(v) for k, v in sorted(config.strategy_params.items())},
            "state": strategy.state_identity(),
        }
        """Stored with every version's strategy state: who wrote it (checked at start)."""
        self._lock = asyncio.Lock()
        self._changed = asyncio.Condition()
        """Notified when a version is published (or the server closes). (Its waiters resume
        one by one as each takes the lock: a thousand long-polls then send their answers
        spread over as many turns of the loop, not all at once; futures woken together cost
        the 1,000-robot round ~230 MiB more peak memory.)"""
        self._selection_waits: dict[str, set[asyncio.Future[None]]] = {}
        """Long-polls of robots the open round leaves out, by robot: done when it takes them in."""
        self._version = -1
        self._names: list[str] = []
        self._weights: list[npt.NDArray[np.floating]] = []
        self._signature: tuple[tuple[str, str, tuple[int, ...]], ...] = ()
        self._signed: tuple[TensorMeta, ...] | None = None
        """The description an update last matched ``_signature`` with (descriptions of one
        layout are one remembered tuple: ``fedrl.wire.meta_from_pb``), checked again only
        when another comes."""
        self._snapshot: ModelSnapshot | None = None
        self._bases: dict[int, list[npt.NDArray[np.floating]]] = {}
        self._flat_bases: dict[int, npt.NDArray[np.floating]] = {}
        """Base versions as one flat array each, for models of many small tensors."""
        self._pending: list[_Pending] = []
        self._by_client: dict[str, list[int]] = {}
        """Client id -> base versions of its pending updates (O(1) checks per upload)."""
        self._cleanup: set[asyncio.Task[None]] = set()
        """Removals of folded updates' files and WAL checkpoints, run after the lock is
        released."""
        self._checkpointing: asyncio.Task[None] | None = None
        self._checkpointed_at = 0
        """``store.updates_saved`` when the last checkpoint was started."""
        self._streaming = strategy.stream_weights(1, 0) is not None
        """The strategy's rule is a mean: updates are folded into ``_stream`` as they arrive
        and not kept in memory (fedserver.strategies.streaming)."""
        self._stream: RunningMean | None = None
        """The running sum of the pending updates; None: rebuilt from their files at close."""
        self._pending_bytes = 0
        """Bytes of pending updates held in memory (the spilled ones are not counted)."""
        self._active: set[str] = set()
        self._missed: dict[str, list[int]] = {}
        self._seen: dict[str, float] = {}
        """Active client -> monotonic time it was last heard from (expiry)."""
        self._seen_unsaved: dict[str, float] = {}
        self._seen_flushed = time.monotonic()
        self._norms: list[float] = []
        self._failed_batch: frozenset[str] | None = None
        """Update ids of a batch the strategy could not aggregate (not retried unchanged)."""
        self._commit_failed = False
        self._commit_retry_at = 0.0
        self._round_opened = time.monotonic()
        self._deadline_warned = False
        self._timer: asyncio.Task[None] | None = None
        self._round_figures: dict[str, Any] = {}  # of the last batch: the "aggregated" event
        # Base versions an accepted update may be built on must stay loadable.
        staleness = strategy.max_staleness if strategy.max_staleness is not None else 62
        self._keep = max(config.keep_versions, staleness + 2)
        check_sampling_strategy(config, strategy)
        aggregator = getattr(strategy, "aggregator", None)
        self._rule_minimum = int(aggregator.min_updates()) if aggregator is not None else 1
        """The fewest updates the strategy's rule aggregates (Krum: 2f + 3); a synchronous
        round does not close with fewer, whatever ``min_clients`` says."""
        self._sampler = (
            Sampler(
                sample=config.sample,
                seed=config.sample_seed,
                min_battery=config.min_battery,
                minimum=self._needed,
            )
            if config.sample is not None
            else None
        )
        self._cohort: Cohort | None = None
        """The open round's sampled clients (fedserver.sampling); None: everyone takes part."""
        self._unavailable: dict[str, str] = {}
        """Client -> why it may not be sampled, from its capabilities (with sampling only)."""
        self._grown_at: float | None = None
        """When the open round's cohort was last grown past its deadline (None: not yet)."""
        self._buffer_warned = -2
        """The version ``async_buffer_unreachable`` was last logged at (once per version)."""
        self._upstream_round = UpstreamRound()
        """A site's view of its upstream's open round (:meth:`note_upstream_round`)."""
        self._sites: set[str] = set()
        """Clients that joined as site servers (capability ``kind=site``): see
        :meth:`_norm_bound`."""
        self.upstream: Upstream | None = None
        """Set by ``Upstream.attach``: this server is a site; its rounds close into a sealed
        aggregate for the upstream, and its versions come from :meth:`adopt`."""

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def synchronous(self) -> bool:
        return self.strategy.synchronous

    @property
    def version(self) -> int:
        return self._version

    @property
    def _needed(self) -> int:
        """The fewest updates a synchronous round closes with: ``min_clients``, or the
        strategy's rule minimum if that is larger."""
        return max(self.config.min_clients, self._rule_minimum)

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
        if self.synchronous and self._rule_minimum > self.config.min_clients:
            log_event(
                log,
                "round_minimum",
                level=logging.WARNING,
                strategy=self.config.strategy,
                min_clients=self.config.min_clients,
                rule_needs=self._rule_minimum,
                note=f"a round closes with at least {self._rule_minimum} updates",
            )
        async with self._lock:
            await asyncio.to_thread(self._load_state)
            await self._maybe_aggregate()
        self._timer = asyncio.create_task(self._deadline_loop(), name="round-deadline")

    async def close(self) -> None:
        if self._cleanup:
            await asyncio.wait(set(self._cleanup))
        if self._timer is not None:
            self._timer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._timer
            self._timer = None
        async with self._changed:
            self._changed.notify_all()

    def _load_state(self) -> None:
        if self.store.latest_version() is None and self.config.initial_model is not None:
            arrays = self._initial_model()
            self.store.commit_version(0, arrays, round_number=0)
            log_event(log, "initial_model", source=str(self.config.initial_model))
        self._load_model()
        history = self.store.get_meta(_NORM_HISTORY_KEY)
        self._norms = [float(n) for n in json.loads(history)] if history else []
        clients = self.store.clients()
        self._active = {c.client_id for c in clients if c.active}
        self._sites = {c.client_id for c in clients if c.capabilities.get("kind") == "site"}
        now = time.monotonic()
        self._seen = dict.fromkeys(self._active, now)  # a full timeout after a restart
        self._missed = {c.client_id: self.store.missed_rounds(c.client_id) for c in clients}
        for record in self.store.pending_updates():
            self._load_pending(record)
        if self._version >= 0:  # (what a failed prune left; the pending updates' bases stay)
            bases = [p.record.base_version for p in self._pending]
            self._prune(min([self._version - self._keep + 1, *bases]))
        if self._sampler is not None:
            for c in clients:
                self._note_availability(c.client_id, c.capabilities)
            self._cohort = self._restore_cohort()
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

    def _load_model(self) -> None:
        """Install the newest kept version that reads back intact.

        A damaged newest version (checksum, truncation) is moved to ``corrupt/`` and the
        previous kept version is published again as a *new* version: versions only move
        forward, so robots holding the damaged one are handed the recovered one. State that
        reads back intact but is another strategy's is not damage: see
        :meth:`_restore_strategy`.

        A site's versions are its upstream's, so a site never publishes one of its own: it
        forgets its damaged versions (their rows too, so that the upstream's can be committed
        again under their numbers), serves the newest intact one under its own number, or
        nothing, and takes the upstream's current version when its uplink downloads it."""
        latest = self.store.latest_version()
        if latest is None:
            return
        site = self.upstream is not None
        damaged: list[int] = []
        for version in self.store.kept_versions():
            try:
                arrays = self.store.load_model(version)
                saved = self.store.read_strategy_state(version)
            except (OSError, ValueError) as exc:
                log_event(
                    log, "model_corrupt", level=logging.ERROR, version=version, error=str(exc)
                )
                self.store.quarantine(version)
                if site:
                    self.store.forget_version(version)
                damaged.append(version)
                continue
            state = self._restore_strategy(version, saved)
            if version != latest and not site:
                self._recover(latest, version, arrays, state)
                return
            if version != latest:
                self._site_recovered(latest, version)
            self._install(version, arrays)
            return
        if site:
            self._site_recovered(latest, -1)
            return
        if self.config.initial_model is not None:
            arrays = self._initial_model()
            self.strategy.load_state_dict({})
            self._recover(latest, -1, arrays, {})
            return
        raise RuntimeError(
            f"{self.store.root}: no kept model version reads back intact (damaged: {damaged}); "
            "restore the state directory from a backup, or give --initial-model to restart "
            "from it"
        )

    def _restore_strategy(self, version: int, saved: SavedState) -> Arrays:
        """Load ``saved`` into the strategy and return it; or, if it was written by a strategy
        whose state means something else, raise ``StrategyStateMismatchError`` (nothing
        moved), or with ``reset_strategy_state`` start from empty state and return that."""
        reason = ""
        if not _mismatch(saved, self.strategy.state_identity()):
            try:
                self.strategy.load_state_dict(
                    cast("dict[str, npt.NDArray[np.floating]]", saved.arrays)
                )
                return saved.arrays
            except ValueError as exc:  # (keys it does not keep: also state from before records)
                reason = f": {exc}"
        written = _writer(saved.written_by)
        configured = _writer(self._written_by)
        if not self.config.reset_strategy_state:
            raise StrategyStateMismatchError(
                f"{self.store.root}: version {version}'s strategy state was written by "
                f"{written}, which this server, configured with {configured}, cannot use"
                f"{reason}. Nothing was changed. Restart with the strategy that wrote it, or "
                "pass --reset-strategy-state (reset_strategy_state = true in [server]) to keep "
                f"version {version}'s weights and start the state of strategy "
                f"{self.config.strategy!r} from zero"
            )
        log_event(
            log,
            "strategy_state_reset",
            level=logging.WARNING,
            version=version,
            written_by=written,
            configured=configured,
            reason=reason.removeprefix(": ") or "another state",
        )
        self.strategy.load_state_dict({})
        return {}

    def _site_recovered(self, damaged: int, serving: int) -> None:
        log_event(
            log,
            "model_recovered",
            level=logging.WARNING,
            damaged=damaged,
            source=serving if serving >= 0 else "-",
            published_as="-",
            note="a site serves the newest intact version it has (none: nothing) until it "
            "downloads its upstream's current one",
        )

    def _recover(self, latest: int, source: int, arrays: Arrays, state: Arrays) -> None:
        version = latest + 1
        round_number = min(version + 1, self.config.rounds) if self.synchronous else 0
        self.store.commit_version(
            version,
            arrays,
            round_number=round_number,
            strategy_state=state,
            strategy_record=self._written_by,
        )
        log_event(
            log,
            "model_recovered",
            level=logging.WARNING,
            damaged=latest,
            source=source if source >= 0 else "initial_model",
            published_as=version,
        )
        self._install(version, arrays)

    def _load_pending(self, record: UpdateRecord) -> None:
        try:
            base = self._base_weights(record.base_version)  # its base must still be loadable
        except StaleUpdateError as exc:
            _log_dropped("update_discarded", record, exc)
            self.store.discard_updates([record.update_id])
            return
        try:
            arrays = self.store.load_update(record)
            weights = self._ordered(arrays)
        except (OSError, ValueError, KeyError) as exc:  # a power cut (sync_updates off), a bad disk
            _log_dropped("update_lost", record, exc)
            self.store.forget_update(record.update_id)
            return
        self._add_pending(record, weights, _distance(weights, base))

    # -- client calls -------------------------------------------------------------------------
    async def join(self, client_id: str, capabilities: Mapping[str, str]) -> JoinResult:
        _check_id("client_id", client_id)
        _check_fields("capabilities", capabilities, self.config.limits.max_capabilities_bytes)
        unavailable = self._availability(capabilities)  # (refuses a malformed value)
        async with self._lock:
            rejoined = await _persist(self.store.upsert_client, client_id, capabilities)
            self._active.add(client_id)
            self._seen[client_id] = time.monotonic()
            self._missed.setdefault(client_id, [])
            if capabilities.get("kind") == "site":
                self._sites.add(client_id)
            else:
                self._sites.discard(client_id)
            self._gauge_clients()
            if self._sampler is not None:
                self._set_unavailable(client_id, unavailable)
                # (refills the cohort; a member that docked may leave one that has all
                # reported: the round then closes now, not at its deadline)
                await self._maybe_aggregate()
        caps: dict[str, Any] = {f"cap_{k}": v for k, v in capabilities.items()}
        log_event(
            log, "client_joined", client=client_id, rejoined=rejoined, version=self._version, **caps
        )
        return JoinResult(self._version, rejoined)

    async def leave(self, client_id: str, reason: str) -> None:
        if len(reason) > _MAX_REASON:
            raise InvalidRequestError(f"the leave reason is longer than {_MAX_REASON} characters")
        async with self._lock:
            self._require_client(client_id)
            await _persist(self.store.deactivate_client, client_id)
            self._drop_client(client_id)
            log_event(log, "client_left", client=client_id, reason=reason or "-")
            await self._maybe_aggregate()

    def touch(self, client_id: str) -> None:
        """Note that ``client_id`` was heard from (keeps it from expiring)."""
        if client_id in self._active:
            self._seen[client_id] = time.monotonic()
            self._seen_unsaved[client_id] = time.time()

    async def revoke(
        self, client_ids: set[str], *, before: Mapping[str, float] | None = None
    ) -> bool:
        """The credentials of ``client_ids`` were revoked: deregister them and drop their
        updates not yet aggregated (they are no longer trusted). Returns False if the state
        could not be written (the caller tries again later).

        ``before`` (client id -> revocation time, seconds since the epoch): only what dates
        from before each one's revocation, for a server that starts after revocations it did
        not see happen (made while it was down, or just before it stopped). An update received
        later came with a new credential; a client heard from later (``last_seen``, saved
        every 30 s) stays registered."""
        async with self._lock:
            if before is None:
                dropped = [p for p in self._pending if p.record.client_id in client_ids]
                active = client_ids & self._active
            else:
                seen = {c.client_id: c.last_seen for c in self.store.clients()}
                dropped = [
                    p
                    for p in self._pending
                    if p.record.client_id in client_ids
                    and p.record.received < before[p.record.client_id]
                ]
                active = {
                    c for c in client_ids & self._active if seen.get(c, -math.inf) < before[c]
                }
            if not dropped and not active:
                return True

            def persist() -> None:
                for cid in active:
                    self.store.deactivate_client(cid)
                self.store.discard_updates([p.record.update_id for p in dropped])

            try:
                await _persist(persist)
            except StorageError as exc:
                log_event(log, "revoke_failed", level=logging.ERROR, error=str(exc))
                return False
            for cid in active:
                self._drop_client(cid)
            self._remove_pending({p.record.update_id for p in dropped})
            log_event(
                log,
                "clients_revoked",
                level=logging.WARNING,
                clients=",".join(sorted(client_ids)),
                dropped_updates=len(dropped),
                deregistered=len(active),
            )
            await self._maybe_aggregate()
            return True

    async def wait_for_version(
        self, after_version: int, timeout: float, *, selected: str = ""
    ) -> ModelSnapshot | None:
        """The current snapshot once its version exceeds ``after_version`` (None on timeout).

        ``selected``: the robot asks only for a version whose round selects it
        (``only_if_selected``). If the round that ``after_version`` opens leaves it out when the
        call starts, the call also ends, with that version, as soon as the round takes it in
        (a member's place refilled with it, the site selected by its upstream): a robot waiting
        out a long-poll would hold the round up for as long."""
        # (NaN waits not at all, anything over max_wait is capped; the value is the client's)
        timeout = 0.0 if math.isnan(timeout) else min(max(timeout, 0.0), self.config.max_wait)

        def newer() -> bool:
            return self._snapshot is not None and (
                self._snapshot.version > after_version or self.run_complete
            )

        if newer():
            return self._snapshot
        if not (bool(selected) and self.left_out(selected, after_version)):
            async with self._changed:
                try:
                    await asyncio.wait_for(self._changed.wait_for(newer), timeout)
                except TimeoutError:
                    return None
            return self._snapshot
        # (a robot left out: woken by a new version or by the round taking it in)
        picked: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._selection_waits.setdefault(selected, set()).add(picked)

        async def published() -> None:
            async with self._changed:
                await self._changed.wait_for(newer)

        version = asyncio.ensure_future(published())
        try:
            await asyncio.wait(
                {version, picked}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
            )
        finally:
            if not version.done():
                version.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await version
            waits = self._selection_waits.get(selected)
            if waits is not None:
                waits.discard(picked)
                if not waits:
                    del self._selection_waits[selected]
        if newer() or not self.left_out(selected, after_version):
            return self._snapshot  # (the newer version, or after_version: it was taken in)
        return None

    def _wake_selected(self) -> None:
        """End the wait of left-out robots' long-polls whose robot the open round now takes
        in (its cohort or the upstream's round changed)."""
        for client_id in [c for c in self._selection_waits if not self.left_out(c, self._version)]:
            for woken in self._selection_waits.pop(client_id):
                if not woken.done():
                    woken.set_result(None)

    @property
    def updates_saved(self) -> int:
        """A count that changes whenever an update is saved: pass the value read before
        :meth:`check_header` to :meth:`submit`, which then looks for an earlier copy of the
        update again only if one may have been saved meanwhile."""
        return self.store.updates_saved

    def check_header(self, header: UpdateHeader, *, lookup: bool = True) -> UploadResult | None:
        """Early checks before the data is received; returns the old result for a retry
        (``lookup=False``: known not to be one)."""
        _check_id("client_id", header.client_id)
        _check_id("update_id", header.update_id)
        _check_fields("metrics", header.metrics, self.config.limits.max_capabilities_bytes)
        if header.meta.total_bytes > self.config.max_upload_bytes:
            raise PayloadTooLargeError(
                f"update of {header.meta.total_bytes} bytes exceeds this server's limit of "
                f"{self.config.max_upload_bytes} bytes (max_upload_mb)"
            )
        previous = self.store.find_update(header.update_id) if lookup else None
        if previous is not None:
            if previous.client_id != header.client_id:  # (an id is its robot's: never answer
                # for another, nor let one robot's id shadow another's update)
                raise InvalidUpdateError(
                    f"update id {header.update_id!r} belongs to another client's update: "
                    "send this update under a fresh id"
                )
            return self._duplicate_result(previous)
        if self.upstream is not None:
            self._check_site(header)
        if header.kind == "initial":
            if self._version >= 0:
                raise OutOfOrderError(
                    f"a global model already exists (version {self._version}); download it "
                    "instead of uploading an initial model"
                )
            return None
        self._require_client(header.client_id)
        if not 1 <= header.num_samples <= self.config.max_num_samples:
            raise InvalidUpdateError(
                f"num_samples {header.num_samples} is out of range: a trained update claims "
                f"1..{self.config.max_num_samples} samples (max_num_samples)"
            )
        self._check_trained_header(header)
        return None

    def open_update_file(self, header: UpdateHeader) -> TensorFileWriter | None:
        """Where a trained update's bytes can be written while they arrive (see
        :meth:`submit`); None for an initial model. Call after :meth:`check_header`."""
        if header.kind != "trained":
            return None
        return self.store.open_update(header.update_id, header.meta)

    async def submit(
        self,
        header: UpdateHeader,
        arrays: Arrays,
        written: TensorFileWriter | None = None,
        *,
        checked_at: int | None = None,
    ) -> UploadResult:
        """Validate, persist and take in one update; aggregate if that completes a batch.

        ``written``, from :meth:`open_update_file`, holds the upload's bytes already; it is
        committed if the update is accepted as sent. The caller aborts it in every case (a
        no-op after commit), so a refused update leaves no file behind."""
        async with self._lock:
            # (the duplicate lookup again only if an update was saved since the early check)
            early = self.check_header(header, lookup=checked_at != self.updates_saved)
            if early is not None:
                return early
            if header.kind == "initial":
                return await self._submit_initial(header, arrays)
            small = header.meta.total_bytes <= _INLINE_BYTES
            record, weights, norm = await _persist(
                self._accept, header, arrays, written, inline=small
            )
            self._add_pending(record, weights, norm)
            if self.store.updates_saved - self._checkpointed_at >= _CHECKPOINT_UPDATES:
                self._checkpoint_soon()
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
                norm=round(norm, 6),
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
        remaining = self._deadline() - time.monotonic()
        return Status(
            global_version=self._version,
            round=self.round,
            state=state,
            registered_clients=len(self._active),
            pending_updates=len(self._pending),
            seconds_to_deadline=remaining if self.synchronous else math.inf,
            rounds_total=self.config.rounds,
            registered=client_id in self._active,
            reported_this_round=bool(client_id) and client_id in self._by_client,
            missed_rounds=list(self._missed.get(client_id, [])),
            not_selected=self.left_out(client_id, self._version),
            cohort_size=0 if self._cohort is None else len(self._cohort.members),
        )

    def left_out(self, client_id: str, version: int) -> bool:
        """Whether the round that ``version`` opens is sampled and its cohort (as it stands
        now: places may still be refilled) leaves ``client_id`` out; at a site, also whether
        the upstream left the whole site out of it."""
        if version != self._version or not client_id:
            return False
        if not self._upstream_round.selected:
            return True
        return self._cohort is not None and client_id not in self._cohort.members

    # -- validation ---------------------------------------------------------------------------
    def _require_client(self, client_id: str) -> None:
        if client_id not in self._active:
            raise UnknownClientError(
                f"client {client_id!r} is not registered (never joined, or left): call Join first"
            )

    def _check_site(self, header: UpdateHeader) -> None:
        """What a site server refuses: an initial model (its models come from upstream), and
        updates while its closed round waits for the upstream's next version."""
        if header.kind == "initial":
            raise OutOfOrderError(
                "this is a site server: its models come from its upstream server, not from an "
                "initial upload"
            )
        if self.upstream is not None and self.upstream.sealed is not None:
            raise StaleUpdateError(
                f"round {self.round} closed at this site (version {self._version}); its "
                "aggregate is with the upstream server: download the next version"
            )
        if not self._upstream_round.selected:
            raise StaleUpdateError(
                f"this site was not selected by its upstream server for round {self.round} "
                "(the upstream samples its sites, --sample): this update is not counted; wait "
                "for the next version"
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
        if self._cohort is not None and header.client_id not in self._cohort.members:
            raise StaleUpdateError(
                f"client {header.client_id!r} was not selected for round {self.round} (the "
                f"server samples {len(self._cohort.members)} robot(s) per round, --sample): "
                "this update is not counted; wait for the next version, whose round may "
                "select this robot"
            )
        if not self.strategy.accepts_staleness(staleness):
            raise StaleUpdateError(
                f"update is {staleness} versions stale (base {base}, global {self._version}); "
                f"strategy {self.config.strategy!r} accepts at most {self.strategy.max_staleness}"
            )
        bases = self._by_client.get(header.client_id, [])
        if bases and (self.synchronous or base in bases):
            what = f"round {self.round}" if self.synchronous else f"base version {base}"
            raise DuplicateUpdateError(
                f"client {header.client_id!r} already submitted an update for {what}"
            )
        if header.meta.tensors is not self._signed:  # (else: the layout that matched last)
            if header.meta.signature() != self._signature:
                raise InvalidUpdateError(_signature_mismatch(self._signature, header.meta))
            self._signed = header.meta.tensors

    def _check_initial(self, arrays: Arrays) -> None:
        _check_model(arrays)

    def _initial_model(self) -> Arrays:
        """The ``initial_model`` file's arrays (read by the caller, or now), checked."""
        if self._initial is None:
            assert self.config.initial_model is not None
            self._initial = load_initial_model(self.config.initial_model)
        return self._initial

    def _accept(
        self, header: UpdateHeader, arrays: Arrays, written: TensorFileWriter | None
    ) -> tuple[UpdateRecord, list[npt.NDArray[np.floating]], float]:
        """Worker-thread part of submit: finiteness, delta, clipping, persistence."""
        weights = self._ordered(arrays)
        base = self._base_weights(header.base_version)  # raises if no longer kept
        # (a model of many small tensors is worked on as one: a few numpy calls, not a few
        # per tensor; same values;
        # and its delta is taken once, in float64, for both the norm and the fold)
        flat = self._flattened(weights, header.base_version, base)
        delta = None if flat is None else np.subtract(flat[0][0], flat[1][0], dtype=np.float64)
        norm = self._delta_norm(weights, base, delta)
        if self.config.clip_norm is not None and norm > self.config.clip_norm:
            raw = [w - b for w, b in zip(weights, base, strict=True)]
            clipped = clip_update_norm(raw, self.config.clip_norm)
            weights = [(b + d).astype(b.dtype) for b, d in zip(base, clipped, strict=True)]
            norm = global_norm(clipped)
            delta = None  # (of the upload as sent)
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
        if self._streaming:
            if self._stream is None and not self._pending:
                self._stream = RunningMean(self._weights)
            if self._stream is not None and delta is not None:
                coeff, weight = self._stream_weights(record)
                self._stream.fold_delta(record.update_id, delta, coeff, weight)
            elif self._stream is not None:
                self._fold(self._stream, record, weights, base)
        return record, weights, norm

    def _fold(
        self,
        stream: RunningMean,
        record: UpdateRecord,
        weights: list[npt.NDArray[np.floating]],
        base: list[npt.NDArray[np.floating]],
    ) -> None:
        coeff, weight = self._stream_weights(record)
        stream.fold(record.update_id, weights, base, coeff, weight)

    def _stream_weights(self, record: UpdateRecord) -> tuple[float, float]:
        staleness = self._version - record.base_version
        weights = self.strategy.stream_weights(record.num_samples, staleness)
        if weights is None:
            raise RuntimeError(f"strategy {self.config.strategy!r} does not stream")
        return weights

    def _flattened(
        self,
        weights: list[npt.NDArray[np.floating]],
        version: int,
        base: list[npt.NDArray[np.floating]],
    ) -> tuple[list[npt.NDArray[np.floating]], list[npt.NDArray[np.floating]]] | None:
        """``([weights], [base])`` each as one flat array, for a model whose tensors average
        under ``_FLAT_TENSOR_BYTES`` (the copy costs less than the per-tensor numpy calls it
        saves) and share one dtype; None otherwise."""
        nbytes = sum(w.nbytes for w in weights)
        if len(weights) < 2 or nbytes > _FLAT_TENSOR_BYTES * len(weights):
            return None
        if len({w.dtype for w in weights}) != 1:
            return None
        flat_base = self._flat_bases.get(version)
        if flat_base is None:
            flat_base = np.concatenate([b.reshape(-1) for b in base])
            if version in self._bases:
                self._flat_bases[version] = flat_base
        return [np.concatenate([w.reshape(-1) for w in weights])], [flat_base]

    def _delta_norm(
        self,
        weights: list[npt.NDArray[np.floating]],
        base: list[npt.NDArray[np.floating]],
        delta: npt.NDArray[np.float64] | None = None,
    ) -> float:
        """The L2 norm of ``weights - base`` (of ``delta``, the flat model's float64 delta,
        if given), which also proves every weight finite (NaN and Inf propagate into it);
        refuses the update otherwise, and one whose delta does not fit in float32 (as the
        float32 difference of the per-tensor path would overflow)."""
        if delta is not None:
            norm = math.sqrt(float(np.dot(delta, delta)))
            if norm > _FLOAT32_MAX:
                norm = math.inf
        else:
            norm = _distance(weights, base)
        if math.isfinite(norm):
            return norm
        for name, w in zip(self._names, weights, strict=True):
            if not np.isfinite(w).all():
                raise InvalidUpdateError(f"tensor {name!r} contains NaN or Inf; update rejected")
        raise InvalidUpdateError("the update is too far from the global model (overflow)")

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

        cohort = self._draw_cohort(0)
        meta = (
            {}
            if cohort is None or self._sampler is None
            else {_COHORT_KEY: self._sampler.encode(cohort)}
        )

        def persist() -> None:
            self.store.save_update(record, arrays)
            try:
                self.store.commit_version(
                    0, arrays, round_number=0, applied=[record.update_id], meta=meta
                )
            except (OSError, sqlite3.Error) as exc:
                if self._committed_anyway(0, exc):
                    return
                # (else the retry of this upload would be answered as a duplicate, with no
                # version 0 to show for it)
                with contextlib.suppress(OSError, sqlite3.Error):
                    self.store.forget_update(record.update_id)
                raise

        await _persist(persist)
        self._install(0, arrays)
        self._cohort = cohort
        if cohort is not None:
            self._log_cohort("cohort_selected", cohort)
        self._round_opened = time.monotonic()
        self._grown_at = None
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
        if self.upstream is not None and self.upstream.sealed is not None:
            return False  # a site's closed round waits for the upstream's next version
        if not self._upstream_round.selected:
            return False  # (its updates from before it was told: dropped at the next version)
        if self._failed_batch is not None and self._failed_batch == frozenset(
            p.record.update_id for p in self._pending
        ):
            return False  # the strategy refused exactly this batch: wait until it changes
        if self._commit_failed and time.monotonic() < self._commit_retry_at:
            return False  # the disk failed the last commit: retry at most twice a second
        if not self.synchronous:
            return len(self._pending) >= self.strategy.buffer_size
        reported = self._by_client.keys()
        if len(reported) < self._needed:
            return False
        overdue = time.monotonic() >= self._deadline()
        if self._cohort is not None:  # a sampled round waits for its (active) members only
            return overdue or self._cohort.members & self._active <= reported
        # (the subset test runs only once as many clients reported as are active)
        return overdue or (len(reported) >= len(self._active) and self._active <= reported)

    async def _maybe_aggregate(self) -> None:
        """Aggregate the pending batch if it is complete; called under the lock. Memory is
        changed only once the new version is durable (see the module docstring)."""
        await self._refill_cohort()  # (a client left or expired: its place goes to another)
        if not self._ready():
            self._warn_unfillable_buffer()
            return
        batch = list(self._pending)
        ids = frozenset(p.record.update_id for p in batch)
        started = time.perf_counter()
        before = self.strategy.state_dict()
        outcome = await asyncio.to_thread(self._aggregate, batch)
        if outcome.weights is None:
            self.strategy.load_state_dict(before)
            self._failed_batch = ids
            log_event(
                log,
                "aggregation_failed",
                level=logging.ERROR,
                round=self.round,
                updates=len(batch),
                reason=outcome.error,
                note="nothing published; the round stays open until its batch changes",
            )
            return
        reported = {p.record.client_id for p in batch}
        expected = self._active if self._cohort is None else self._cohort.members & self._active
        missed = sorted(expected - reported) if self.synchronous else []
        arrays = dict(zip(self._names, outcome.weights, strict=True))
        norms = (self._norms + outcome.norms)[-self.config.norm_bound_window :]
        if self.upstream is not None:
            await self._seal(batch, arrays, missed, norms, before, started)
            return
        state = self.strategy.state_dict()
        cohort = self._draw_cohort(self._version + 1)
        try:
            await _persist(
                self._commit, self._version + 1, arrays, ids, state, missed, norms, cohort
            )
        except StorageError as exc:
            self.strategy.load_state_dict(before)
            self._commit_failed = True
            self._commit_retry_at = time.monotonic() + _COMMIT_RETRY
            log_event(
                log,
                "commit_failed",
                level=logging.ERROR,
                version=self._version + 1,
                error=str(exc),
                note=f"the batch is kept; retrying every {_COMMIT_RETRY:g} s",
            )
            return
        self._norms = norms
        self._remove_pending(ids)
        if len(ids) > _REMOVE_INLINE:
            self._remove_files(ids)
        await self._published(
            arrays, len(batch), reported, missed, time.perf_counter() - started, cohort
        )

    def _warn_unfillable_buffer(self) -> None:
        """Warn (once per version) when an asynchronous buffer cannot fill: every active
        client has an update pending, yet fewer than ``buffer_size``. A client has at most one
        update per base version, so nothing is published until more clients join; with site
        servers as clients (one aggregate per version each) that is for good. Not aggregated
        anyway: at a fleet's start, while robots are still joining, the first updates would
        then make versions of a batch far smaller than the operator asked for."""
        pending = len(self._pending)
        if (
            self.synchronous
            or self._buffer_warned == self._version
            or not 0 < pending < self.strategy.buffer_size
            or not self._active <= self._by_client.keys()
        ):
            return
        self._buffer_warned = self._version
        log_event(
            log,
            "async_buffer_unreachable",
            level=logging.WARNING,
            version=self._version,
            pending=pending,
            buffer_size=self.strategy.buffer_size,
            active_clients=len(self._active),
            note="every active client has an update pending and sends no other on this "
            "version: nothing is published until more clients join; set buffer_size to at "
            "most the number of clients (of site servers, at a global server of sites)",
        )

    async def _seal(
        self,
        batch: list[_Pending],
        arrays: Mapping[str, npt.NDArray[Any]],
        missed: list[str],
        norms: list[float],
        before: dict[str, npt.NDArray[np.floating]],
        started: float,
    ) -> None:
        """A site's round closed: persist its aggregate for the upstream (``fedserver.
        upstream``) instead of publishing it; the robots' updates stay pending until the
        upstream's next version is adopted. A failed write is retried like a failed commit."""
        from fedserver.upstream import SiteAggregate

        assert self.upstream is not None
        agg = SiteAggregate(
            update_id=f"site-{uuid.uuid4().hex}",
            base_version=self._version,
            round=self.round,
            num_samples=self._site_samples(batch),
            applied=tuple(sorted(p.record.update_id for p in batch)),
            missed=tuple(missed),
            arrays=dict(arrays),
            state=self.strategy.state_dict(),
            state_before=before,
        )
        try:
            await _persist(self.upstream.seal, agg)
        except StorageError as exc:
            self.strategy.load_state_dict(before)
            self._commit_failed = True
            self._commit_retry_at = time.monotonic() + _COMMIT_RETRY
            log_event(log, "site_seal_failed", level=logging.ERROR, error=str(exc))
            return
        self._commit_failed = False
        self._norms = norms
        log_event(
            log,
            "site_round_closed",
            round=agg.round,
            base=agg.base_version,
            updates=len(batch),
            samples=agg.num_samples,
            claimed=sum(p.record.num_samples for p in batch),
            missed=",".join(missed) or "-",
            update=agg.update_id,
            seconds=round(time.perf_counter() - started, 4),
            **self._round_figures,  # (fedserver.tracking: the round's scalars, step = round)
        )
        self.upstream.wake()

    def _site_samples(self, batch: list[_Pending]) -> int:
        """The weight a site's aggregate of ``batch`` goes upstream with.

        A rule that weighs the robots by their ``num_samples`` (the weighted mean) counts
        them all: the sum, which makes weighted FedAvg at both levels flat FedAvg. Every other
        rule (uniform mean, median, trimmed mean, Krum, Bulyan, geometric median, ...)
        ignores the claims inside the site, so the site does not forward them unchecked
        either: each robot counts for at most the batch's lower median claim, which a
        minority cannot move. A robot whose update the rule discarded can then no longer
        decide how much its whole site weighs at the global server (SECURITY.md)."""
        counts = sorted(p.record.num_samples for p in batch)
        if getattr(getattr(self.strategy, "aggregator", None), "weighted", False):
            return sum(counts)
        median = counts[(len(counts) - 1) // 2]
        return sum(min(c, median) for c in counts)

    @property
    def upstream_round(self) -> UpstreamRound:
        """A site's view of its upstream's open round (defaults: selected, no deadline)."""
        return self._upstream_round

    def note_upstream_round(self, version: int, upstream_round: UpstreamRound) -> bool:
        """What the upstream now says of the round ``version`` opens (``fedserver.upstream``
        asks after joining, and while the site is left out); ignored, False, if this site is
        no longer at ``version``."""
        if version != self._version:
            return False
        if upstream_round != self._upstream_round:
            self._set_upstream_round(upstream_round)
        return True

    def _set_upstream_round(self, upstream_round: UpstreamRound) -> None:
        self._upstream_round = upstream_round
        self._wake_selected()
        cut = upstream_round.deadline is not None and upstream_round.deadline < (
            self._round_opened + self.config.round_deadline
        )
        if upstream_round.selected and not cut:
            return
        log_event(
            log,
            "upstream_round",
            version=self._version,
            selected=upstream_round.selected,
            closes_in=round(upstream_round.deadline - time.monotonic(), 3)
            if upstream_round.deadline is not None
            else "-",
            note="the upstream left this site out of the round: its robots wait"
            if not upstream_round.selected
            else "the round closes early enough to reach the upstream's deadline",
        )

    def _deadline(self) -> float:
        """When the open round closes (``time.monotonic()``) with ``min_clients`` updates:
        after ``round_deadline``, and at a site no later than its upstream's deadline allows
        (``UpstreamRound.deadline``). A site's round opens when it adopts a version, after
        the upstream's did: with its own deadline alone it closed after the upstream's round
        had, and the upstream dropped the whole site's round for one straggling robot."""
        own = self._round_opened + self.config.round_deadline
        cap = self._upstream_round.deadline
        return own if cap is None else min(own, cap)

    def set_rounds(self, rounds: int) -> None:
        """A site runs as many rounds as its upstream (``Upstream.attach``, before start)."""
        if rounds != self.config.rounds:
            self.config = replace(self.config, rounds=rounds)

    async def adopt(
        self,
        version: int,
        arrays: Mapping[str, npt.NDArray[Any]],
        *,
        rounds: int,
        counted: bool,
        upstream_round: UpstreamRound | None = None,
    ) -> bool:
        """Publish the upstream's ``version`` as this site's own (a site's only way to a new
        version); False if the site has it already.

        A sealed round built on an older version is committed with it: its robots' updates
        as applied to ``version`` when the upstream took the aggregate (``counted``), else
        dropped; so are, in synchronous mode, updates of an open round the upstream moved
        past. The sealed aggregate is removed only after the commit (a crash between: it is
        older than the latest version at the next start, and dropped then).
        ``upstream_round``: what the upstream said of the round ``version`` opens (asked
        before publishing it, so no robot of a left-out site trains it); None: nothing."""
        async with self._lock:
            if version <= self._version:
                return False
            named = dict(arrays)
            self._check_initial(named)
            sealed = self.upstream.sealed if self.upstream is not None else None
            if sealed is not None and sealed.base_version >= version:
                sealed = None
            pending = {p.record.update_id: p for p in self._pending}
            applied = [u for u in sealed.applied if u in pending] if sealed and counted else []
            dropped = [
                u
                for u, p in pending.items()
                if u not in applied
                and (
                    (sealed is not None and u in sealed.applied)
                    or (self.synchronous and p.record.base_version < version)
                )
            ]
            config = replace(self.config, rounds=rounds) if rounds != self.config.rounds else None
            closed = sealed.round if sealed is not None else 0
            # a sealed round's strategy state goes with the version if the upstream counted
            # its aggregate, else the state before it (kept with the aggregate: the state in
            # memory may be either, after a restart)
            kept = None if sealed is None else sealed.state if counted else sealed.state_before
            state = self.strategy.state_dict() if kept is None else dict(kept)
            norms = [round(n, 9) for n in self._norms]
            meta = {_NORM_HISTORY_KEY: json.dumps(norms)}
            # a sampling site draws the cohort of the round this version opens, stored with it
            cohort = (
                self._sampler.open(version + 1, self._available())
                if self._sampler is not None and version < rounds
                else None
            )
            if cohort is not None and self._sampler is not None:
                meta[_COHORT_KEY] = self._sampler.encode(cohort)

            def persist() -> None:
                # (the dropped updates first: void whatever happens next, and none may be
                # loaded back as pending once the version is committed)
                if dropped:
                    self.store.discard_updates(dropped)
                latest = self.store.latest_version()
                if latest is None or latest < version:  # (else a retry: a step after it failed)
                    self.store.commit_version(
                        version,
                        named,
                        round_number=min(version, rounds),
                        applied=applied,
                        strategy_state=state,
                        strategy_record=self._written_by,
                        meta=meta,
                        missed=[(c, closed) for c in sealed.missed] if sealed else (),
                    )
                self._prune(version - self._keep + 1)
                if sealed is not None and self.upstream is not None:
                    self.upstream.unseal()

            await _persist(persist)
            if kept is not None:
                self.strategy.load_state_dict(state)
            if config is not None:
                self.config = config
            self._remove_pending(set(applied) | set(dropped))
            if sealed is not None:
                for client in sealed.missed:
                    self._missed.setdefault(client, []).append(closed)
            self._install(version, named)
            self._cohort = cohort
            self._commit_failed = False
            self._failed_batch = None
            self._round_opened = time.monotonic()
            self._set_upstream_round(upstream_round or UpstreamRound())
            self._deadline_warned = False
            self._grown_at = None
            if self.metrics:
                self.metrics.version_published(version, 0.0)
            log_event(
                log,
                "upstream_version",
                version=version,
                round=closed,
                applied=len(applied),
                dropped=len(dropped),
                complete=self.run_complete,
            )
            if cohort is not None:
                self._log_cohort("cohort_selected", cohort)
            await self._publish()
            return True

    async def _published(
        self,
        arrays: Mapping[str, npt.NDArray[Any]],
        updates: int,
        reported: set[str],
        missed: list[str],
        elapsed: float,
        cohort: Cohort | None,
    ) -> None:
        """Memory follows the committed version: install it, open the next round, tell."""
        self._commit_failed = False
        self._failed_batch = None
        closed_round = self.round
        for client in missed:
            self._missed.setdefault(client, []).append(closed_round)
        self._install(self._version + 1, arrays)
        self._cohort = cohort
        self._round_opened = time.monotonic()
        self._deadline_warned = False
        self._grown_at = None
        if self.metrics:
            self.metrics.version_published(self._version, elapsed)
        log_event(
            log,
            "aggregated",
            version=self._version,
            round=closed_round if self.synchronous else 0,
            strategy=self.config.strategy,
            updates=updates,
            reported=",".join(sorted(reported)),
            missed=",".join(missed) or "-",
            seconds=round(elapsed, 4),
            complete=self.run_complete,
            **self._round_figures,  # update norms and staleness (fedserver.tracking reads them)
        )
        if cohort is not None:
            self._log_cohort("cohort_selected", cohort)
        await self._publish()

    def _commit(
        self,
        version: int,
        arrays: Arrays,
        applied: frozenset[str],
        state: Arrays,
        missed: list[str],
        norms: list[float],
        cohort: Cohort | None,
    ) -> None:
        """Worker-thread part of an aggregation: the new version, durably (with the sampled
        cohort of the round it opens, if any, and the round's missed rows). Raises only if
        the version did not commit: once it has, the caller must move to it (a retry could
        not commit it again), so what fails after the COMMIT is logged, not raised."""
        meta = {_NORM_HISTORY_KEY: json.dumps([round(n, 9) for n in norms])}
        if cohort is not None and self._sampler is not None:
            meta[_COHORT_KEY] = self._sampler.encode(cohort)
        try:
            self.store.commit_version(
                version,
                arrays,
                round_number=self.round,
                applied=sorted(applied),
                strategy_state=state,
                strategy_record=self._written_by,
                meta=meta,
                missed=[(c, self.round) for c in missed],
                remove_applied=len(applied) <= _REMOVE_INLINE,  # else after the lock is released
            )
        except (OSError, sqlite3.Error) as exc:
            if not self._committed_anyway(version, exc):
                raise
        self._prune(version - self._keep + 1)

    def _committed_anyway(self, version: int, exc: Exception) -> bool:
        """After ``version``'s commit raised ``exc``: whether its transaction committed all
        the same (a step after the COMMIT failed), which is then logged."""
        try:
            latest = self.store.latest_version()
        except sqlite3.Error:
            return False
        if latest is None or latest < version:
            return False
        log_event(
            log,
            "post_commit_error",
            level=logging.ERROR,
            version=version,
            error=f"{type(exc).__name__}: {exc}",
            note="the version is committed and is published; only what followed failed",
        )
        return True

    def _prune(self, keep_from: int) -> None:
        """Delete the model files of versions older than ``keep_from`` (worker thread). A
        failure is logged, not raised: the version that asked is committed already, and the
        next version's prune (or the next start's) deletes what this one left."""
        try:
            self.store.prune_models(keep_from)
        except OSError as exc:
            log_event(
                log,
                "models_not_pruned",
                level=logging.WARNING,
                keep_from=keep_from,
                error=f"{type(exc).__name__}: {exc}",
                note="old model files stay until the next version or the next start",
            )

    def _aggregate(self, batch: list[_Pending]) -> _Outcome:
        """Run the strategy on the norm-bounded batch (worker thread); never raises for a
        batch the strategy cannot take, returns the reason instead."""
        # (site aggregates neither set the bound nor are remembered for it: _norm_bound)
        robots = [p for p in batch if p.record.client_id not in self._sites]
        bound = self._norm_bound([p.norm for p in robots])
        try:
            # (from the pending records: a streamed batch never holds its deltas)
            self._round_figures = round_figures(
                [min(p.norm, bound) for p in batch],
                [self._version - p.record.base_version for p in batch],
            )
            with np.errstate(over="ignore", invalid="ignore"):  # non-finite is checked below
                if self._streaming:
                    result = self._aggregate_stream(batch, bound)
                else:
                    updates = [self._client_update(p, bound) for p in batch]
                    result = self.strategy.aggregate(self._weights, updates)
                out = [
                    np.asarray(r, dtype=g.dtype) for r, g in zip(result, self._weights, strict=True)
                ]
        except (AggregationError, FloatingPointError) as exc:
            return _Outcome(None, str(exc))
        if not all(np.isfinite(a).all() for a in out):
            return _Outcome(None, f"strategy {self.config.strategy!r} produced NaN/Inf")
        return _Outcome(out, "", [min(p.norm, bound) for p in robots if p.norm > 0])

    def _aggregate_stream(self, batch: list[_Pending], bound: float) -> list[Any]:
        """The mean rule from the running sum: the updates folded in as they arrived, the
        ones longer than ``bound`` scaled down to it by a correction term each (read back
        from their files, one at a time)."""
        stream = self._stream
        if stream is None or stream.ids != {p.record.update_id for p in batch}:
            stream = RunningMean(self._weights)  # after a restart, or an update was dropped
            for p in batch:
                weights = p.weights or self._ordered(self.store.map_update(p.record))
                self._fold(stream, p.record, weights, self._base_weights(p.record.base_version))
            self._stream = stream

        def corrections() -> Iterator[tuple[list[Any], list[Any], float]]:
            for p in batch:
                if p.norm > bound:
                    _log_bounded(p, bound)
                    weights = p.weights or self._ordered(self.store.map_update(p.record))
                    coeff = self._stream_weights(p.record)[0] * (bound / p.norm - 1.0)
                    yield weights, self._base_weights(p.record.base_version), coeff

        return self.strategy.apply(self._weights, stream.mean(corrections()))

    def _norm_bound(self, norms: list[float]) -> float:
        """The longest delta this batch may contribute (inf when the bound is off), from the
        norms of its robots' updates, ``norms``, and the remembered ones.

        The aggregates of site servers (clients that joined with ``kind=site``) are bounded
        by it too but are not part of it: a site's aggregate is a mean of its robots'
        (bounded) deltas, shorter the more robots it averages, so against the other sites'
        norms (two sites: the lower median *is* the bigger site's) a small site was cut down
        and the global model was no longer flat FedAvg. A global server of sites only thus
        bounds nothing adaptively (``clip_norm`` still applies); one of sites and robots
        bounds every update against its robots' norms, and a robot that claims to be a site
        gains nothing but losing its say in the bound."""
        if not self.config.norm_bound:
            return math.inf
        # zero deltas (a learner still in its burn-in) say nothing about an update's scale
        pool = sorted(n for n in self._norms + norms if n > 0)
        if not pool:
            return math.inf
        reference = pool[(len(pool) - 1) // 2]  # the lower median
        return self.config.norm_bound * reference

    def _remove_files(self, update_ids: frozenset[str]) -> None:
        """Delete folded updates' files in a worker thread, off the lock: a round of a
        thousand robots would otherwise hold the next round's first uploads for it."""

        async def remove() -> None:
            try:
                await asyncio.to_thread(self.store.remove_update_files, update_ids)
            except OSError as exc:  # left for the next start's cleanup
                log_event(log, "update_files_not_removed", level=logging.WARNING, error=str(exc))

        task = asyncio.create_task(remove(), name="remove-update-files")
        self._cleanup.add(task)
        task.add_done_callback(self._cleanup.discard)

    async def _publish(self) -> None:
        async with self._changed:
            self._changed.notify_all()
        self._checkpoint_soon()

    def _checkpoint_soon(self) -> None:
        """Checkpoint the state database's WAL in a worker thread, off the lock, one at a time
        (while one runs, another call does nothing). Called after each publication and
        periodic save, and every ``_CHECKPOINT_UPDATES`` saved updates: a WAL left to grow for
        a round made its commit slow (5,000 small updates: ~0.42 s instead of ~0.15 s)."""
        if self._checkpointing is not None and not self._checkpointing.done():
            return
        self._checkpointed_at = self.store.updates_saved

        async def run() -> None:
            try:
                await asyncio.to_thread(self.store.checkpoint)
            except (OSError, sqlite3.Error) as exc:  # (the next one copies what this did not)
                log_event(log, "wal_checkpoint_failed", level=logging.WARNING, error=str(exc))

        task = asyncio.create_task(run(), name="wal-checkpoint")
        self._checkpointing = task
        self._cleanup.add(task)
        task.add_done_callback(self._cleanup.discard)

    async def _deadline_loop(self) -> None:
        """Close overdue rounds, retry failed commits, expire silent clients; wakes at least
        once a second, and survives any error of one pass (logged)."""
        while True:
            remaining = self._deadline() - time.monotonic()
            await asyncio.sleep(min(max(remaining, 0.05), 1.0))
            try:
                await self._tick()
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("deadline_loop_error")

    async def _tick(self) -> None:
        await self._expire_clients()
        if self._commit_failed:
            async with self._lock:
                await self._maybe_aggregate()
        if not self.synchronous or self._version < 0 or self.run_complete:
            return
        if time.monotonic() < self._deadline():
            return
        async with self._lock:
            reported = self._by_client.keys()
            if len(reported) < self._needed and not self._deadline_warned:
                self._deadline_warned = True
                log_event(
                    log,
                    "deadline_passed",
                    level=logging.WARNING,
                    round=self.round,
                    reported=len(reported),
                    min_clients=self.config.min_clients,
                    **(
                        {"rule_needs": self._rule_minimum}
                        if self._rule_minimum > self.config.min_clients
                        else {}
                    ),
                    note=f"waiting for {self._needed} updates",
                )
            await self._grow_cohort()
            await self._maybe_aggregate()

    async def _expire_clients(self) -> None:
        """Deregister clients silent for ``client_timeout``; save ``last_seen`` now and then."""
        now = time.monotonic()
        timeout = self.config.limits.client_timeout
        silent = sorted(c for c in self._active if now - self._seen.get(c, now) > timeout)
        flush = now - self._seen_flushed >= _SEEN_FLUSH and self._seen_unsaved
        if not silent and not flush:
            return
        async with self._lock:
            seen, self._seen_unsaved = self._seen_unsaved, {}
            self._seen_flushed = now
            try:
                await _persist(self._save_seen, seen, silent)
                self._checkpoint_soon()  # (the WAL stays bounded between versions too)
            except StorageError as exc:
                self._seen_unsaved = {**seen, **self._seen_unsaved}
                log_event(log, "last_seen_not_saved", level=logging.WARNING, error=str(exc))
                return
            for cid in silent:
                self._drop_client(cid)
                log_event(log, "client_expired", client=cid, silent_seconds=round(timeout))
            if silent:
                await self._maybe_aggregate()

    def _save_seen(self, seen: Mapping[str, float], silent: list[str]) -> None:
        if seen:
            self.store.touch_clients(seen)
        for cid in silent:
            self.store.deactivate_client(cid)

    # -- client sampling (fedserver.sampling) -------------------------------------------------
    def _availability(self, capabilities: Mapping[str, str]) -> str | None:
        """Why a client reporting ``capabilities`` may not be sampled (None: it may, or there
        is no sampling); a malformed availability value is refused."""
        if self._sampler is None:
            return None
        try:
            return unavailable_reason(capabilities, self._sampler.min_battery)
        except ValueError as exc:
            raise InvalidRequestError(f"capabilities: {exc}") from exc

    def _note_availability(self, client_id: str, capabilities: Mapping[str, str]) -> None:
        """At start: a stored value this server cannot read makes the client unavailable
        (it was accepted when sampling was off; its next join is checked)."""
        try:
            reason = self._availability(capabilities)
        except InvalidRequestError as exc:
            reason = str(exc)
        self._unavailable.pop(client_id, None)
        if reason is not None:
            self._unavailable[client_id] = reason

    def _set_unavailable(self, client_id: str, reason: str | None) -> None:
        was = self._unavailable.get(client_id)
        if reason is None:
            self._unavailable.pop(client_id, None)
        else:
            self._unavailable[client_id] = reason
        if was != reason:
            log_event(
                log,
                "client_availability",
                client=client_id,
                available=reason is None,
                reason=reason or "-",
            )

    def _available(self) -> set[str]:
        """Active clients that may be sampled."""
        return {c for c in self._active if c not in self._unavailable}

    def _draw_cohort(self, version: int) -> Cohort | None:
        """The cohort of the round that publishing ``version`` opens (None: no sampling, or
        the run is complete at ``version``)."""
        if self._sampler is None or version >= self.config.rounds:
            return None
        return self._sampler.open(version + 1, self._available())

    def _restore_cohort(self) -> Cohort | None:
        """At start (worker thread): the open round's stored cohort, or one drawn now."""
        if self._sampler is None or self._version < 0 or self.run_complete:
            return None
        stored = self._sampler.decode(self.store.get_meta(_COHORT_KEY), self.round)
        if stored is not None:
            self._log_cohort("cohort_restored", stored)
            return stored
        cohort = self._sampler.open(self.round, self._available(), self._by_client.keys())
        self.store.set_meta(_COHORT_KEY, self._sampler.encode(cohort))
        self._log_cohort("cohort_selected", cohort)
        return cohort

    async def _refill_cohort(self) -> None:
        """Give the places of members that left or became unavailable (before reporting),
        and places not filled yet, to available clients; under the lock. A failed write
        leaves the cohort as it was (the next change retries)."""
        if self._sampler is None or self._cohort is None:
            return
        cohort = self._sampler.refill(self._cohort, self._available(), self._by_client.keys())
        if cohort is not None and await self._save_cohort(cohort):
            self._cohort = cohort
            self._log_cohort("cohort_changed", cohort)
            self._wake_selected()

    async def _save_cohort(self, cohort: Cohort) -> bool:
        """Store the open round's changed cohort; False (logged) if the disk refused it."""
        assert self._sampler is not None
        try:
            await _persist(self.store.set_meta, _COHORT_KEY, self._sampler.encode(cohort))
        except StorageError as exc:
            log_event(log, "cohort_not_saved", level=logging.WARNING, error=str(exc))
            return False
        return True

    async def _grow_cohort(self) -> None:
        """Past the deadline, with fewer updates than the round needs: add as many robots as
        are missing to the cohort (the next available ones in key order), once per
        ``round_deadline``. Members that are alive but do not report (a robot that refused
        the model sits the round out) would otherwise hold a sampled round for good, since
        only members may report. Under the lock."""
        if self._sampler is None or self._cohort is None or self.run_complete:
            return
        missing = self._needed - len(self._by_client)
        now = time.monotonic()
        if missing <= 0 or (
            self._grown_at is not None and now < self._grown_at + self.config.round_deadline
        ):
            return
        cohort = self._sampler.grow(self._cohort, self._available(), missing)
        if cohort is None or not await self._save_cohort(cohort):
            return
        added = sorted(cohort.members - self._cohort.members)
        self._cohort = cohort
        self._grown_at = now
        self._wake_selected()
        log_event(
            log,
            "cohort_grown",
            level=logging.WARNING,
            round=cohort.round,
            reported=len(self._by_client),
            needed=self._needed,
            added=",".join(added[:_LOGGED_MEMBERS]),
            selected=len(cohort.members),
            note="the deadline passed with too few updates: more robots take part",
        )

    def _log_cohort(self, event: str, cohort: Cohort) -> None:
        members = sorted(cohort.members)
        shown = ",".join(members[:_LOGGED_MEMBERS]) + (
            f",...(+{len(members) - _LOGGED_MEMBERS})" if len(members) > _LOGGED_MEMBERS else ""
        )
        # (said when a round opens: a cohort filling up as robots join is no news, nor is a
        # round that opens before any robot joined: its places fill as they do)
        short = (
            event != "cohort_changed"
            and bool(self._active)
            and self._sampler is not None
            and self._sampler.short(cohort)
        )
        log_event(
            log,
            event,
            level=logging.WARNING if short else logging.INFO,
            round=cohort.round,
            selected=len(members),
            available=len(self._available()),
            registered=len(self._active),
            members=shown or "-",
            **(
                {"note": "fewer robots available than --sample: the round takes all"}
                if short
                else {}
            ),
        )

    # -- helpers ------------------------------------------------------------------------------
    def _install(self, version: int, arrays: Mapping[str, npt.NDArray[Any]]) -> None:
        self._version = version
        self._names = list(arrays)
        self._weights = [np.asarray(a) for a in arrays.values()]
        meta, views = prepare(arrays)
        self._signature = meta.signature()
        self._signed = None
        self._snapshot = ModelSnapshot(version, self.round, meta, views, self.run_complete)
        self._bases[version] = self._weights
        # A few recent bases stay in memory; older ones are read back from disk when needed.
        for old in [v for v in self._bases if v <= version - _BASES_IN_MEMORY]:
            del self._bases[old]
            self._flat_bases.pop(old, None)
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
        except ValueError as exc:  # damaged on disk: unusable as a base
            log_event(log, "model_corrupt", level=logging.ERROR, version=version, error=str(exc))
            raise StaleUpdateError(
                f"base version {version} can no longer be read by the server; download the latest"
            ) from exc
        self._bases[version] = self._ordered(arrays)
        return self._bases[version]

    def _ordered(self, arrays: Arrays) -> list[npt.NDArray[np.floating]]:
        return [np.asarray(arrays[n]) for n in self._names]

    def _client_update(self, pending: _Pending, bound: float) -> ClientUpdate:
        """The strategy's view of one update, its delta scaled down to ``bound`` if longer
        (a spilled update is mapped from its file here).

        The delta (and a bounded update's weights) is lazy (``fedserver.strategies.lazy``):
        the rules read it a column block at a time, each block computed as it is read, so a
        batch of n updates costs blocks at close, not n deltas (nor n copies of the spilled
        updates: their files are mapped, not read)."""
        record = pending.record
        weights = pending.weights
        if weights is None:
            weights = self._ordered(self.store.map_update(record))
        base = self._base_weights(record.base_version)
        lazy = [lazy_delta(w, b) for w, b in zip(weights, base, strict=True)]
        if pending.norm > bound:
            scale = bound / pending.norm
            lazy = [d.times(np.asarray(scale, dtype=d.dtype)) for d in lazy]
            weights = as_arrays([lazy_sum(b, d) for b, d in zip(base, lazy, strict=True)])
            _log_bounded(pending, bound)
        delta = as_arrays(lazy)
        return ClientUpdate(
            client_id=record.client_id,
            weights=weights,
            delta=delta,
            num_samples=record.num_samples,
            staleness=self._version - record.base_version,
        )

    def _add_pending(
        self, record: UpdateRecord, weights: list[npt.NDArray[np.floating]], norm: float
    ) -> None:
        nbytes = sum(w.nbytes for w in weights)
        budget = self.config.limits.pending_memory_mb * (1 << 20)
        # (a streamed update is in the running sum: only its file keeps it whole)
        keep = not self._streaming and self._pending_bytes + nbytes <= budget
        if keep:
            self._pending_bytes += nbytes
        self._pending.append(_Pending(record, weights if keep else None, norm, nbytes))
        self._by_client.setdefault(record.client_id, []).append(record.base_version)

    def _remove_pending(self, update_ids: set[str] | frozenset[str]) -> None:
        self._stream = None  # (a new version, or fewer updates: the next close starts anew)
        kept = []
        for p in self._pending:
            if p.record.update_id not in update_ids:
                kept.append(p)
            elif p.weights is not None:
                self._pending_bytes -= p.nbytes
        self._pending = kept
        self._by_client = {}
        for p in kept:
            self._by_client.setdefault(p.record.client_id, []).append(p.record.base_version)

    def _drop_client(self, client_id: str) -> None:
        self._active.discard(client_id)
        self._seen.pop(client_id, None)
        self._gauge_clients()

    def _gauge_clients(self) -> None:
        if self.metrics:
            self.metrics.set_clients(len(self._active))


def _identity(state: object) -> str:
    """A strategy's ``state_identity`` as text: ``server_opt=adam``."""
    if not isinstance(state, Mapping):
        return repr(state)
    return ", ".join(f"{k}={v}" for k, v in sorted(state.items())) or "(none)"


def _mismatch(saved: SavedState, identity: Mapping[str, str]) -> bool:
    """Whether ``saved``'s record says it is another strategy's state than ``identity``'s
    (False if it holds no state, or no record)."""
    if not saved.arrays or saved.written_by is None:
        return False
    return bool(saved.written_by.get("state") != identity)


def _writer(record: Mapping[str, Any] | None) -> str:
    """Who wrote a version's strategy state (``Coordinator._written_by``), as text."""
    if record is None:
        return "a strategy this server did not record (the state predates the record)"
    params = record.get("params") or {}
    shown = f" -S {' -S '.join(f'{k}={v}' for k, v in params.items())}" if params else ""
    return f"strategy {record.get('strategy')!r}{shown} (state: {_identity(record.get('state'))})"


_BLOCK = 1 << 16
"""Elements per block of the norm computation (small temporaries that stay in cache)."""
_FLAT_TENSOR_BYTES = 64 << 10
"""Models whose tensors average up to this size are folded and measured as one flat array."""


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _distance(a: list[npt.NDArray[np.floating]], b: list[npt.NDArray[np.floating]]) -> float:
    """``||a - b||`` over all tensors, accumulated in float64 block by block: one pass over
    the update with no model-sized temporary (NaN / Inf / overflow give a non-finite result)."""
    total = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for x, y in zip(a, b, strict=True):
            fx, fy = x.reshape(-1), y.reshape(-1)
            for i in range(0, fx.size, _BLOCK):
                d = (fx[i : i + _BLOCK] - fy[i : i + _BLOCK]).astype(np.float64)
                total += float(np.dot(d, d))
    return math.sqrt(total)


def _log_bounded(pending: _Pending, bound: float) -> None:
    log_event(
        log,
        "update_bounded",
        client=pending.record.client_id,
        update=pending.record.update_id,
        norm=f"{pending.norm:.6g}",
        bound=f"{bound:.6g}",
    )


def _log_dropped(event: str, record: UpdateRecord, why: Exception) -> None:
    log_event(
        log,
        event,
        level=logging.WARNING,
        update=record.update_id,
        client=record.client_id,
        error=str(why),
    )


def _check_id(what: str, value: str) -> None:
    if not is_valid_id(value):
        raise InvalidUpdateError(f"{what} {value[:160]!r} is invalid: use {ID_RULE}")


def _check_fields(what: str, fields: Mapping[str, object], max_bytes: int) -> None:
    """Bound a client-sent map: at most 64 entries of safe keys, ``max_bytes`` in total."""
    if len(fields) > _MAX_FIELDS:
        raise InvalidRequestError(f"{what}: {len(fields)} entries (at most {_MAX_FIELDS})")
    size = 0
    for key, value in fields.items():
        if not _KEY_RE.fullmatch(key):
            raise InvalidRequestError(
                f"{what}: key {key[:80]!r} is invalid (1-64 letters, digits and _.-)"
            )
        size += len(key) + len(str(value))
    if size > max_bytes:
        raise InvalidRequestError(
            f"{what} take {size} bytes; the limit is {max_bytes} (max_capabilities_bytes)"
        )


async def _persist(fn: Callable[..., T], *args: Any, inline: bool = False) -> T:
    """Run a store write in a worker thread (``inline``: in the event loop, for work shorter
    than the hop to a thread); disk and database errors become ``StorageError``
    (UNAVAILABLE to the client: nothing was kept, retry)."""
    try:
        return fn(*args) if inline else await asyncio.to_thread(fn, *args)
    except (OSError, sqlite3.Error) as exc:
        log_event(log, "storage_error", level=logging.ERROR, error=f"{type(exc).__name__}: {exc}")
        raise StorageError(
            "the server could not write its state (disk full or an I/O error); "
            "nothing was kept: retry later"
        ) from exc


def _signature_mismatch(
    expected: tuple[tuple[str, str, tuple[int, ...]], ...], meta: PayloadMeta
) -> str:
    """What differs, in a message of bounded size (the names are the caller's: at most five
    are quoted, each cut to 64 characters)."""
    want = {name: (dtype, shape) for name, dtype, shape in expected}
    got = {t.name: (t.dtype, t.shape) for t in meta.tensors}
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    if missing or extra:
        return (
            f"tensor names differ from the global model: missing {_names(missing)}, "
            f"unexpected {_names(extra)}"
        )
    for name, (dtype, shape) in want.items():
        if got[name] != (dtype, shape):
            return (
                f"tensor {name!r}: expected dtype {dtype} shape {list(shape)}, "
                f"got dtype {got[name][0][:32]} shape {list(got[name][1])[:32]}"
            )
    return "tensor order differs from the global model's order " + _names(
        [n for n, _, _ in expected]
    )


def _names(names: list[str], limit: int = 5) -> str:
    listed = ", ".join(shown(n) for n in names[:limit])
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return f"[{listed}{more}]"
