"""Sites: a federation server that is a robot of another server (``fedserver --upstream``).

A fleet spread over several sites runs one *site server* per site and one *global* server. A
site server serves its own robots exactly as a standalone server does, except where its
versions come from:

1. it joins the upstream with its credential (the upstream sees one robot per site), downloads
   the upstream's version ``v`` and publishes exactly that as its own version ``v`` (a site's
   versions are the upstream's, and so is its number of rounds);
2. its robots' round closes under its own strategy and rules (deadline, ``min_clients``, norm
   bound); instead of publishing the result, the coordinator *seals* it: the site aggregate
   ``a`` (the site's model built on ``v``), its weight ``n`` (the total of its robots'
   ``num_samples``; under a rule that does not weigh by samples, each capped at the round's
   median, so that robots the rule discarded do not weigh the site) and the ids of their
   updates are written to ``STATE/upstream/`` (fsynced) before anything else happens, and the
   site takes no more updates for that round;
3. this module sends ``a`` upstream as one trained update on base ``v`` with
   ``num_samples = n`` (at most the ``max_num_samples`` the upstream announced at join:
   :meth:`Upstream._sendable_samples`), under an update id chosen when it was sealed, and
   long-polls for the upstream's next version, which it publishes to its robots as its
   version ``v + 1`` (committing its robots' updates as applied to it, and only then
   removing the sealed aggregate).

With sample-weighted FedAvg at both levels that is flat FedAvg: the site's delta is
``sum_i n_i d_i / n``, and the upstream's weighted mean of the sites' deltas is
``sum_sites n (sum_i n_i d_i / n) / sum n = sum_i n_i d_i / N``, the mean over all robots.

Restarts lose nothing: the robots' updates stay in the site's state until the upstream's next
version is committed, and the sealed aggregate is on disk before the upstream hears of it. A
site that restarts sends a sealed aggregate again with the same update id; the upstream
answers a repeat as a duplicate (``Coordinator._duplicate_result``), so it counts once. While
it waits, the site asks the upstream's status between long-polls, like a robot: an upstream
that no longer holds the aggregate (a power cut under group commit) gets it again.

An upstream that is unreachable (or refuses the credential) is retried with backoff, each
failure logged as ``upstream_unreachable`` (``upstream_refused``), up to
``UpstreamConfig.retry_max_delay`` between attempts; meanwhile the site serves its last
version (before the first contact, none: its robots wait for one). If the upstream moves on
without the site (its synchronous round closed at its deadline, or it refused the aggregate
as stale), the site publishes the newer version and its robots' updates for the old round
are dropped, as in a flat server whose round closed without them. An *asynchronous* upstream
publishes versions whenever other sites' updates arrive: the site then holds newer versions
back until its open round is closed and sent on its own base (the upstream weighs it by
staleness), and then publishes the newest.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy.typing as npt

from fedrl.errors import Refusal
from fedrl.files import write_atomic
from fedrl.pem import tls_file_problem
from fedserver.config import UpstreamConfig, check_site_strategy
from fedserver.logfmt import log_event
from fedserver.store import read_tensors, write_tensors_atomic
from fedserver.uplink import Uplink, UplinkCredentials, UplinkError, UpstreamModel, UpstreamRun

if TYPE_CHECKING:
    from fedserver.coordinator import Coordinator, UpstreamRound

log = logging.getLogger("fedserver")
T = TypeVar("T")
Arrays = dict[str, npt.NDArray[Any]]

_INITIAL_DELAY = 0.5
_MAX_MODEL_BYTES = 1 << 62
"""No cap of our own on the upstream's model: the upstream is trusted by the operator."""
_GIVE_UP = frozenset({Refusal.STALE_UPDATE, Refusal.DUPLICATE_UPDATE, Refusal.OUT_OF_ORDER})
"""Refusals of a sealed aggregate that end its sending: the upstream moved on without it (it is
dropped), or holds another aggregate of this site for the round (a duplicate: it counted)."""


@dataclass(frozen=True, kw_only=True)
class SiteAggregate:
    """A closed site round, waiting for the upstream's next version."""

    update_id: str
    """The id it is sent upstream under (chosen once: a resend is a duplicate there)."""
    base_version: int
    """The upstream (= site) version the round was built on."""
    round: int
    num_samples: int
    """The aggregate's weight upstream: the sum of the robots' ``num_samples``, each capped
    at the round's median claim under a rule that does not weigh by samples
    (``Coordinator._site_samples``)."""
    applied: tuple[str, ...]
    """Ids of the robots' updates folded into it (committed as applied to the next version)."""
    missed: tuple[str, ...]
    """Robots that were registered but did not report in this round."""
    arrays: Arrays
    state: Arrays | None = None
    """The site strategy's state after the round (a server optimiser's moments): committed
    with the upstream's next version if the upstream counted the aggregate. None: not known
    (an aggregate sealed by a version of the server that did not keep it)."""
    state_before: Arrays | None = None
    """Its state before the round: what the site goes back to if the upstream did not count
    the aggregate (the round's updates are then dropped)."""


class SiteFiles:
    """``STATE/upstream/``: the sealed aggregate (``sealed.fedrlt`` + ``sealed.json``, the
    JSON written last and removed first, so it names only complete tensor files; with a
    stateful strategy, also its state after and before the round, ``sealed.state.fedrlt`` and
    ``sealed.state-before.fedrlt``) and what the upstream announced (``run.json``)."""

    def __init__(self, state_dir: Path) -> None:
        self.root = Path(state_dir) / "upstream"
        self._tensors = self.root / "sealed.fedrlt"
        self._state = {
            "state": self.root / "sealed.state.fedrlt",
            "state_before": self.root / "sealed.state-before.fedrlt",
        }
        self._record = self.root / "sealed.json"
        self._run = self.root / "run.json"

    def save(self, agg: SiteAggregate) -> None:
        write_tensors_atomic(self._tensors, agg.arrays, sync=True)
        states = {"state": agg.state or {}, "state_before": agg.state_before or {}}
        for name, arrays in states.items():
            if arrays:
                write_tensors_atomic(self._state[name], arrays, sync=True)
            else:
                self._state[name].unlink(missing_ok=True)
        record = {
            "update_id": agg.update_id,
            "base_version": agg.base_version,
            "round": agg.round,
            "num_samples": agg.num_samples,
            "applied": list(agg.applied),
            "missed": list(agg.missed),
            "states": sorted(name for name, arrays in states.items() if arrays),
        }
        write_atomic(self._record, lambda f: f.write(json.dumps(record).encode()), sync=True)

    def load(self) -> SiteAggregate | None:
        """The sealed aggregate, or None; a damaged one (a bad disk) is logged and dropped:
        the robots' updates it came from are still pending and build it again."""
        if not self._record.exists():
            return None
        try:
            record = json.loads(self._record.read_text())
            # (a record without "states" was sealed before they were kept: not known)
            kept = record.get("states")
            states: dict[str, Arrays | None] = {"state": None, "state_before": None}
            if kept is not None:
                states = {name: {} for name in states}
                states.update({str(n): read_tensors(self._state[str(n)]) for n in kept})
            return SiteAggregate(
                update_id=str(record["update_id"]),
                base_version=int(record["base_version"]),
                round=int(record["round"]),
                num_samples=int(record["num_samples"]),
                applied=tuple(str(u) for u in record["applied"]),
                missed=tuple(str(c) for c in record["missed"]),
                arrays=read_tensors(self._tensors),
                state=states["state"],
                state_before=states["state_before"],
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log_event(log, "site_aggregate_lost", level=logging.ERROR, error=str(exc))
            self.clear()
            return None

    def clear(self) -> None:
        self._record.unlink(missing_ok=True)
        self._tensors.unlink(missing_ok=True)
        for path in self._state.values():
            path.unlink(missing_ok=True)

    def save_rounds(self, rounds: int) -> None:
        write_atomic(self._run, lambda f: f.write(json.dumps({"rounds": rounds}).encode()))

    def load_rounds(self) -> int | None:
        try:
            return int(json.loads(self._run.read_text())["rounds"])
        except (OSError, ValueError, KeyError, TypeError):
            return None


def read_credentials(config: UpstreamConfig) -> UplinkCredentials:
    """The credential files ``config`` names, read once (errors name the file)."""

    def read(path: Path | None) -> bytes | None:
        if path is None:
            return None
        try:
            return path.read_bytes()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read upstream credential file: {exc}") from exc

    token = read(config.token_file)
    text = None if token is None else token.decode().strip()
    if text is not None and (not text or any(c.isspace() for c in text)):
        raise ValueError(f"{config.token_file}: the upstream token is empty or has whitespace")
    ca, cert, key = read(config.tls_ca), read(config.tls_cert), read(config.tls_key)
    # (PEM checked here: gRPC would only find a broken one at each handshake, and retry)
    problem = tls_file_problem(ca=config.tls_ca, cert=config.tls_cert, key=config.tls_key)
    if problem is not None:
        role, path, reason = problem
        raise ValueError(f"upstream tls_{role} {path}: {reason}")
    return UplinkCredentials(
        tls_ca=ca,
        tls_cert=cert,
        tls_key=key,
        tls_server_name=config.tls_server_name,
        token=text,
    )


class Upstream:
    """The site server's link to its upstream: :meth:`attach` to the coordinator before it
    starts, :meth:`start` once it has, :meth:`close` at the end.

    The coordinator calls :meth:`seal` (in a worker thread, under its lock) when a round
    closes and reads :attr:`sealed`; everything else happens in this object's task, which
    calls :meth:`Coordinator.adopt` to publish an upstream version."""

    def __init__(self, config: UpstreamConfig, state_dir: Path) -> None:
        self.config = config
        self.files = SiteFiles(state_dir)
        self._credentials = read_credentials(config)
        self._sealed: SiteAggregate | None = None
        self._sent: str | None = None
        """Update id of the sealed aggregate the upstream acknowledged (or refused)."""
        self._counted = True
        """Whether the upstream took the sealed aggregate (False: refused, it moved on)."""
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._adopting: asyncio.Future[bool] | None = None
        """The :meth:`Coordinator.adopt` under way (shielded: :meth:`close` waits for it)."""
        self._coordinator: Coordinator | None = None
        self._run: UpstreamRun | None = None
        self._held: UpstreamModel | None = None
        """A newer version of an asynchronous upstream, held back while the site's round is
        open (:meth:`_defers`)."""
        self._rng = random.Random()
        self._behind_logged = False

    @property
    def sealed(self) -> SiteAggregate | None:
        """The closed round waiting for the upstream's next version (None: the round is open)."""
        return self._sealed

    def attach(self, coordinator: Coordinator) -> None:
        """Make ``coordinator`` a site of the upstream: load the sealed aggregate and the
        upstream's number of rounds left by an earlier run of this site (call before
        ``coordinator.start()``); refuses an asynchronous strategy (``ValueError``:
        ``check_site_strategy``)."""
        check_site_strategy(coordinator.config, coordinator.strategy)
        self._coordinator = coordinator
        coordinator.upstream = self
        rounds = self.files.load_rounds()
        if rounds is not None:
            coordinator.set_rounds(rounds)
        sealed = self.files.load()
        latest = coordinator.store.latest_version()
        if sealed is not None and latest is not None and sealed.base_version < latest:
            self.files.clear()  # its next version was committed just before a crash
            sealed = None
        self._sealed = sealed
        if sealed is not None:
            log_event(
                log,
                "site_aggregate_loaded",
                base=sealed.base_version,
                update=sealed.update_id,
                samples=sealed.num_samples,
                note="sending it upstream again (a duplicate there if it had arrived)",
            )

    def seal(self, agg: SiteAggregate) -> None:
        """Persist a closed round's aggregate (worker thread; raises ``OSError``)."""
        self.files.save(agg)
        self._sealed = agg
        self._sent = None
        self._counted = True

    def wake(self) -> None:
        """Cut the loop's long-poll short: a round was sealed (the coordinator calls it on
        the event loop, once :meth:`seal` returned)."""
        self._wake.set()

    def unseal(self) -> None:
        """The sealed round is committed (or dropped): forget it, and remove its files (a
        file left by a failing disk is dropped at the next start: older than the latest
        version)."""
        self._sealed = None
        self._sent = None
        try:
            self.files.clear()
        except OSError as exc:
            log_event(log, "site_aggregate_not_removed", level=logging.WARNING, error=str(exc))

    async def start(self) -> None:
        self._task = asyncio.create_task(self._loop(), name="upstream")

    async def close(self) -> None:
        """Stop the loop; a version being adopted is committed first (a cancelled adopt
        would leave its commit running in a worker thread, after the store is closed, and
        the coordinator at the version before)."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        adopting, self._adopting = self._adopting, None
        if adopting is None:
            return
        log_event(log, "upstream_closing", note="committing the version being adopted first")
        try:
            await adopting
        except Exception as exc:  # (the next start adopts it again)
            log_event(log, "upstream_version_not_adopted", level=logging.ERROR, error=str(exc))

    # -- the loop -----------------------------------------------------------------------------
    async def _loop(self) -> None:
        uplink = Uplink(
            self.config.address,
            self.config.client_id,
            self._credentials,
            retry_max_delay=self.config.retry_max_delay,
            min_transfer_rate=self.config.min_transfer_rate,
        )
        try:
            while True:
                try:
                    await self._follow(uplink)
                    return
                except asyncio.CancelledError:
                    raise
                except Exception:  # logged; the site keeps serving what it has, and retries
                    log.exception("upstream_loop_failed")
                    await asyncio.sleep(self.config.retry_max_delay)
        finally:
            await uplink.close()

    async def _follow(self, uplink: Uplink) -> None:
        """Join, then forever: send a sealed aggregate, wait for a newer upstream version,
        publish it; until the upstream's run is complete (then leave it)."""
        coord = self._require()
        await self._join(uplink)
        await self._refresh_round(uplink)  # (a restarted site: the round it is in)
        while True:
            self._wake.clear()  # (before the check: a seal from now on cuts the poll short)
            sealed = self._sealed
            if sealed is not None and self._sent != sealed.update_id:
                await self._push(uplink, sealed)
            held = self._held
            if held is not None and not self._defers(held):  # the newest, at once
                model = await self._next_model(uplink, coord.version, wait=0.0)
            else:
                after = held.version if held is not None else coord.version
                model = await self._next_model(uplink, after, wait=self.config.poll)
            if model is None:
                await self._check_held(uplink)
                if not coord.upstream_round.selected:  # (a place refilled with this site?)
                    await self._refresh_round(uplink)
                continue
            if self._defers(model):
                self._held = model
                log_event(
                    log,
                    "upstream_version_deferred",
                    version=model.version,
                    note="the site's open round is finished and sent first (async upstream)",
                )
                continue
            self._held = None
            # (asked before it is published: a left-out site's robots never start its round)
            asked = None if model.run_complete else await self._round_of(uplink, model.version)
            await self._adopt(model, asked)
            if model.run_complete:
                with contextlib.suppress(UplinkError):
                    await uplink.leave("run complete", self.config.call_timeout)
                log_event(log, "upstream_run_complete", version=model.version)
                return

    def _defers(self, model: UpstreamModel) -> bool:
        """Whether to hold a newer upstream version back. Never with a synchronous upstream
        (a newer version there means its round closed without this site: the site's round is
        void). With an asynchronous one, a site round that is open (with updates) or sealed
        but not yet sent is finished and sent first, on its own base (the upstream weighs it
        by staleness), instead of being dropped; then the newest version is adopted."""
        run = self._run
        if run is None or run.synchronous or model.run_complete:
            return False
        sealed = self._sealed
        if sealed is not None:
            return self._sent != sealed.update_id
        return self._require().status().pending_updates > 0

    async def _next_model(self, uplink: Uplink, after: int, *, wait: float) -> UpstreamModel | None:
        """One long-poll (``wait`` seconds) for a version newer than ``after``; None if none
        came, or when a round was sealed meanwhile (cut short: the aggregate goes out at
        once). An upstream whose version is behind this site's is logged (once)."""
        download = asyncio.ensure_future(
            self._retrying(
                "download",
                lambda: uplink.download(after, wait, self.config.call_timeout, _MAX_MODEL_BYTES),
                uplink,
            )
        )
        woken = asyncio.ensure_future(self._wake.wait())
        try:
            await asyncio.wait({download, woken}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (download, woken):
                if not task.done():
                    task.cancel()
            # (asyncio.wait, not a gather with CancelledError suppressed: that also swallowed
            # this task's own cancellation when close() came while it waited here, after the
            # download had finished, and the loop went on: close() then waited for ever)
            await asyncio.wait({download, woken})
        if download.cancelled():
            return None
        result = download.result()
        if not isinstance(result, int):
            return result
        if result < after and not self._behind_logged:
            self._behind_logged = True
            log_event(
                log,
                "upstream_behind",
                level=logging.ERROR,
                upstream=self.config.address,
                upstream_version=result,
                site_version=after,
                note="the upstream is at an older version than this site (its state was "
                "reset?); the site waits for it to pass this site's version",
            )
        return None

    async def _join(self, uplink: Uplink) -> None:
        caps = {"kind": "site", "software": "fedserver"}
        run = await self._retrying("join", lambda: uplink.join(caps, self.config.call_timeout))
        self._run = run
        log_event(
            log,
            "upstream_joined",
            upstream=self.config.address,
            version=run.global_version,
            rounds=run.rounds,
            strategy=run.strategy,
            mode="sync" if run.synchronous else "async",
            max_num_samples=run.max_num_samples or "-",
        )
        if self.files.load_rounds() != run.rounds:  # (a restart knows them before contact)
            await asyncio.to_thread(self.files.save_rounds, run.rounds)

    async def _push(self, uplink: Uplink, sealed: SiteAggregate) -> None:
        """Send the sealed aggregate (same id on every attempt); a refusal that says the
        upstream moved on drops it (the next version then replaces the round)."""
        samples = self._sendable_samples(sealed)
        try:
            duplicate = await self._retrying(
                "upload",
                lambda: uplink.upload(
                    update_id=sealed.update_id,
                    weights=sealed.arrays,
                    base_version=sealed.base_version,
                    num_samples=samples,
                    metrics={"site_updates": float(len(sealed.applied))},
                    timeout=self.config.call_timeout,
                ),
                uplink,
            )
        except UplinkError as exc:
            duplicate = exc.refusal is Refusal.DUPLICATE_UPDATE  # (then the round counted)
            if exc.refusal not in _GIVE_UP and exc.refusal is not Refusal.RUN_COMPLETE:
                # an upstream that refuses the aggregate itself (its tensors; num_samples
                # over a max_num_samples it did not announce): an operator's problem; retry
                # slowly, said loudly
                log_event(
                    log,
                    "site_aggregate_refused",
                    level=logging.ERROR,
                    update=sealed.update_id,
                    error=str(exc),
                    note=f"retrying in {self.config.retry_max_delay:g} s",
                )
                await asyncio.sleep(self.config.retry_max_delay)
                return
            log_event(
                log,
                "site_aggregate_refused",
                level=logging.WARNING,
                update=sealed.update_id,
                base=sealed.base_version,
                error=str(exc),
                note="an earlier aggregate of this round (another id) is there already"
                if duplicate
                else "the upstream moved on without this site's round",
            )
            self._sent = sealed.update_id
            self._counted = duplicate
            return
        self._sent, self._counted = sealed.update_id, True
        log_event(
            log,
            "site_aggregate_sent",
            update=sealed.update_id,
            base=sealed.base_version,
            samples=samples,
            robots=len(sealed.applied),
            duplicate=duplicate,
        )

    def _sendable_samples(self, sealed: SiteAggregate) -> int:
        """The weight to send ``sealed`` with: its samples, clamped to the upstream's
        ``max_num_samples`` (logged). A site of robots that are each within their cap can sum
        past the upstream's (10^6 at both by default); the upstream would refuse such an
        aggregate at every resend, shutting the site, and a global round waiting for it, out
        for good. Clamped, the site weighs less than its robots' claims, and the run goes on."""
        cap = self._run.max_num_samples if self._run is not None else None
        if cap is None or sealed.num_samples <= cap:
            return sealed.num_samples
        log_event(
            log,
            "site_samples_clamped",
            level=logging.WARNING,
            update=sealed.update_id,
            samples=sealed.num_samples,
            sent=cap,
            note="the site's samples exceed the upstream's max_num_samples: sent with that "
            "weight instead (raise --max-num-samples at the upstream to weigh the site fully)",
        )
        return cap

    async def _check_held(self, uplink: Uplink) -> None:
        """Between long-polls while an acknowledged aggregate waits: if the upstream no
        longer holds it and published nothing since, send it again (same id)."""
        sealed = self._sealed
        if sealed is None or self._sent != sealed.update_id or not self._counted:
            return
        status = await self._retrying(
            "status", lambda: uplink.status(self.config.call_timeout), uplink
        )
        if (
            status.global_version == sealed.base_version
            and not status.complete
            and not status.reported_this_round
        ):
            log_event(
                log,
                "site_aggregate_resent",
                level=logging.WARNING,
                update=sealed.update_id,
                note="the upstream no longer holds it (restarted after a power cut?)",
            )
            self._sent = None

    async def _round_of(self, uplink: Uplink, version: int) -> UpstreamRound | None:
        """What the upstream says of the round that ``version`` opens, asked before the site
        publishes it: whether it selected this site, and by when the site's aggregate
        must leave to arrive before the upstream's deadline (that deadline less a margin of a
        fifth of the time left, at most ``call_timeout``: the time one upload may take).
        None: the upstream is past that version already, or its run is complete."""
        from fedserver.coordinator import UpstreamRound

        status = await self._retrying(
            "status", lambda: uplink.status(self.config.call_timeout), uplink
        )
        if status.global_version != version or status.complete:
            return None
        left = status.seconds_to_deadline
        deadline = None
        if math.isfinite(left):
            margin = min(self.config.call_timeout, max(left, 0.0) / 5)
            deadline = time.monotonic() + left - margin
        return UpstreamRound(selected=not status.not_selected, deadline=deadline)

    async def _refresh_round(self, uplink: Uplink) -> None:
        """Ask the upstream again about the round of the site's current version (after a
        restart; while left out, in case a place was refilled with this site)."""
        coord = self._require()
        if coord.version < 0 or coord.run_complete:
            return
        upstream_round = await self._round_of(uplink, coord.version)
        if upstream_round is not None:
            coord.note_upstream_round(coord.version, upstream_round)

    async def _adopt(self, model: UpstreamModel, upstream_round: UpstreamRound | None) -> bool:
        coord = self._require()
        run = self._run
        rounds = run.rounds if run is not None else coord.config.rounds
        sealed = self._sealed
        counted = self._counted and sealed is not None and self._sent == sealed.update_id
        adopting = asyncio.ensure_future(
            coord.adopt(
                model.version,
                model.weights,
                rounds=rounds,
                counted=counted,
                upstream_round=upstream_round,
            )
        )
        self._adopting = adopting
        try:
            return await asyncio.shield(adopting)
        finally:
            if adopting.done():  # (else this task was cancelled: close() waits for it)
                self._adopting = None

    # -- retries ------------------------------------------------------------------------------
    async def _retrying(
        self, what: str, call: Callable[[], Awaitable[T]], uplink: Uplink | None = None
    ) -> T:
        """``call`` until it succeeds or fails with a refusal the caller handles. Transport
        failures and "retry later" refusals are retried with backoff, a refused credential
        too (slowly: the operator may fix it), an unknown client after joining again; every
        failure is logged, so an unreachable upstream shows in the log, never as a hang."""
        delay = _INITIAL_DELAY
        attempt = 0
        while True:
            attempt += 1
            try:
                return await call()
            except UplinkError as exc:
                refusal = exc.refusal
                if refusal is Refusal.UNKNOWN_CLIENT and uplink is not None:
                    log_event(log, "upstream_rejoin", level=logging.WARNING, call=what)
                    await self._join(uplink)
                    continue
                auth = refusal in (Refusal.UNAUTHENTICATED, Refusal.PERMISSION_DENIED)
                if not exc.retryable and not auth:
                    raise
                event = "upstream_refused" if auth else "upstream_unreachable"
                if auth:
                    delay = self.config.retry_max_delay
                pause = delay * self._rng.uniform(0.8, 1.2)
                log_event(
                    log,
                    event,
                    level=logging.ERROR if auth else logging.WARNING,
                    upstream=self.config.address,
                    call=what,
                    attempt=attempt,
                    error=str(exc)[:300],
                    retry_in=round(pause, 2),
                )
                await asyncio.sleep(pause)
                delay = min(delay * 2, self.config.retry_max_delay)

    def _require(self) -> Coordinator:
        if self._coordinator is None:
            raise RuntimeError("Upstream.attach(coordinator) was not called")
        return self._coordinator
