"""``fedclient run``: the federated loop of one robot.

Join, pull the global model, train E local episodes, push the update, wait for the next global
version, until the server says the run is complete; then evaluate the final global model. The
loop drives its learner through the learner protocol only (``fedclient.learner.base``) and
knows nothing of torch.

A checkpoint is written after each round's training and before the push, with the update's id,
so a robot that restarts re-sends the same update (the server counts it once) instead of
training the round again. The update itself is ``pending_update-<id>.npz``, written durably
before the checkpoint that names it (``fedclient.run_state``: the loop's state and the
learner's); an update's file is removed only once the committed checkpoint no longer names it.
A round whose training is interrupted (SIGTERM, Ctrl-C) is not recorded: the checkpoint stays
as it was before the round, so a restart trains on that version again and uploads.

An acknowledged update is kept (in memory, and in the checkpoint) until it needs no more
sending: until the robot sees a version published after its acknowledgement (a server that
group-commits updates, its default, makes an update durable only with the next version, so one
that restarted after a power cut may have lost it), or the acknowledgement shows the update's
synchronous round closed already (the upload that completes a round is answered with the
version it went into). Then the checkpoint stops naming it and its file goes, in that order.
While it waits for that version the robot long-polls for at most ``[server].status_poll``
seconds at a time and then asks the server's status; if the server no longer holds the update
and has published nothing since, the robot sends it again (same id, so it is never counted
twice); an answer that the server has it already ends the watch.

Once the run is complete and its final model saved (``model.npz``), the checkpoint records it
(``final_version``): ``fedclient run`` again on the same output directory (a restart during
the final evaluation) evaluates that model again without contacting the server.

While a robot trains, it asks the server's status every ``[server].status_poll`` seconds. If
the run completes meanwhile (asynchronous strategies finish on the fast robots' updates; a
synchronous round may close at its deadline without a straggler), the robot abandons its
round at the next episode boundary instead of finishing training nobody will aggregate, and
goes straight to the final model. The episodes it did are still logged in ``train.jsonl``.

A server that samples its robots (``fedserver --sample``) trains each synchronous round with a
cohort of them. Before it trains on a version, the robot asks the server's status; if the round
that version opens did not select it (``not_selected``), it trains nothing and waits for the
next version, then asks again. If a place in the round frees up meanwhile and goes to it (a
member docked or left), the server ends its wait at once and sends it the version. Its update
would not count anyway (the server refuses it as stale). What the robot reports
about its availability (docked, battery) comes from ``[server] capabilities_file``
(``fedclient.availability``), re-read before each round and every second while it waits
(``CAPABILITIES_CHECK``), so a robot that leaves its dock can be drawn at once. A sampled round
that drew the robot while that file says it is docked or not available (it changed since the
last report, which ``REPORT_INTERVAL`` held back) is not trained either: the robot reports it
as soon as it may, and the server gives the place to another robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym

from fedclient.availability import REPORT_INTERVAL, read_capabilities
from fedclient.client import (
    DuplicateUpdateError,
    FederationClient,
    GlobalModel,
    InvalidRequestError,
    LeftOut,
    OutOfOrderError,
    RetryPolicy,
    RunCompleteError,
    StaleUpdateError,
)
from fedclient.config import RobotConfig
from fedclient.envs import make_env
from fedclient.evaluation import run_evaluation, summarize
from fedclient.hooks import Hooks
from fedclient.learner import make_learner
from fedclient.learner.base import (
    Env,
    EpisodeCallback,
    EpisodeRecord,
    ProximalLearner,
    Weights,
)
from fedclient.model_check import ModelCheck
from fedclient.model_io import as_weights, load_model, save_model, save_model_card
from fedclient.progress import Progress
from fedclient.run_state import (
    PendingUpdate,
    RunState,
    has_checkpoint,
    restore_run,
    save_run,
    save_state,
    update_file,
)
from fedclient.tracking import TrainingLog
from fedrl.availability import unavailable_reason

log = logging.getLogger("fedclient")
_SELECTION_POLL = 20.0
"""Seconds a robot left out of a sampled round long-polls for the next version before it asks
the server's status again: a thousand waiting robots cost the server a hundred small calls a
second, not a thousand. (A place freed up for it ends the long-poll at once.)"""
CAPABILITIES_CHECK = 1.0
"""Seconds between two reads of the capabilities file while a long-poll waits (a change is
reported at once, within ``REPORT_INTERVAL``)."""


class RoundAbandoned(Exception):
    """The run completed while this robot was training; ``records`` are the episodes done."""

    def __init__(self, records: Sequence[EpisodeRecord]) -> None:
        super().__init__(f"run complete after {len(records)} episodes of this round")
        self.records = list(records)


class RoundInterrupted(Exception):
    """The robot is stopping (SIGTERM, Ctrl-C) in the middle of a round's training; ``records``
    are the episodes done. Unlike :class:`RoundAbandoned`, the round still awaits its update."""

    def __init__(self, records: Sequence[EpisodeRecord]) -> None:
        super().__init__(f"interrupted after {len(records)} episodes of this round")
        self.records = list(records)


class _Interruptible(gym.Wrapper[Any, Any, Any, Any]):
    """The training env of one round, which refuses its next ``step`` or ``reset`` once
    ``interrupt`` is set (:class:`RoundInterrupted`). A stopping robot (SIGTERM, Ctrl-C)
    trains in a thread that cannot be cancelled: it must stop driving at its next step, not
    at the end of its episode (up to ``max_episode_steps`` control periods of exploring on).
    The step in progress ends as usual; the refused one halts the base (in the training
    thread, the one that drives it), and closing the env stops it."""

    def __init__(self, env: Env, interrupt: threading.Event) -> None:
        super().__init__(env)
        self._interrupt = interrupt

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self._check()
        return self.env.step(action)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._check()  # (a real base's reset is a recovery, which may drive)
        return self.env.reset(seed=seed, options=options)

    def _check(self) -> None:
        if self._interrupt.is_set():
            bridge = getattr(self.env.unwrapped, "bridge", None)
            if bridge is not None:
                bridge.halt()
            raise RoundInterrupted(())


def _watched(
    progress: Progress,
    log: TrainingLog,
    round_: int,
    stop: threading.Event | None,
    interrupt: threading.Event | None = None,
) -> EpisodeCallback:
    """Episode callback: report progress and metrics; after the first episode that ends once
    ``interrupt`` is set raise :class:`RoundInterrupted`, once ``stop`` is set (the run
    completed) :class:`RoundAbandoned`."""

    def on_episode(record: EpisodeRecord, records: Sequence[EpisodeRecord]) -> None:
        progress.on_episode(record, records)
        log.on_episode(record, round_)
        if interrupt is not None and interrupt.is_set():
            raise RoundInterrupted(records)
        if stop is not None and stop.is_set():
            raise RoundAbandoned(records)

    return on_episode


class FederatedRun:
    """State of one robot's federated run (see the module docstring)."""

    def __init__(self, cfg: RobotConfig, out: Path, env: Env, hooks: Hooks | None = None) -> None:
        self.cfg = cfg
        self.out = out
        self.env = env
        self.hooks = hooks or Hooks()
        self.train_env = self.hooks.training_env(env)
        self.ckpt = out / "checkpoint"
        self.learner = make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        )
        resuming = has_checkpoint(self.ckpt)
        if resuming:
            self.state = restore_run(self.ckpt, self.learner)
            log.info("resuming from %s: %s", self.ckpt, self.state)
        else:
            if (self.ckpt / "checkpoint.json").exists():
                raise ValueError(
                    f"{self.ckpt} holds a checkpoint of fedrl 0.1, which this version does not "
                    "resume; move it away to start this robot afresh"
                )
            self.state = RunState()
        self._saved: RunState | None = self.state if resuming else None
        """The run state of the committed checkpoint (None: none yet)."""
        self._remove_spare_updates()
        self.final_version: int | None = self.state.final_version
        """The run's final global version: set when :meth:`run` returns its model (or the
        checkpoint recorded it), None before."""
        self.log = TrainingLog(out, cfg.tensorboard_dir, fresh=not resuming)
        self._sent: tuple[PendingUpdate, int] | None = None
        """The last acknowledged update and the global version at its acknowledgement, until
        a later version shows the server committed it (see the module docstring)."""
        self._following: GlobalModel | LeftOut | None = None
        """The version after the last update, when its upload brought it back (as LeftOut if
        its round leaves this robot out: no weights came)."""
        self.check = ModelCheck(cfg, env, self.learner, seed=cfg.robot.seed)
        self._facts: dict[str, str] = {}
        """The capabilities file's entries last read well (``fedclient.availability``)."""
        self._facts_error = ""
        self._reported_at = -math.inf
        self._drawn_while_unavailable: int | None = None
        """The version whose round drew this robot while unavailable, last logged (once each)."""

    def client(self) -> FederationClient:
        s = self.cfg.server
        return FederationClient(
            s.address,
            self.cfg.robot.id,
            capabilities=self._capabilities(),
            retry=RetryPolicy(max_elapsed=s.retry_max_elapsed),
            call_timeout=s.call_timeout,
            min_transfer_rate=s.min_transfer_rate,
            credentials=self.cfg.credentials(),
            max_model_bytes=2 * self.check.expected_bytes + 4096,
        )

    def _checkpoint(self) -> None:
        save_run(self.ckpt, self.learner, self.state)
        self._saved = self.state
        self._remove_spare_updates()

    def _remove_spare_updates(self) -> None:
        """Delete the update files the committed checkpoint does not name (a crash between a
        commit and this leaves some behind; the next commit or start removes them)."""
        named = self._saved.pending.file if self._saved and self._saved.pending else None
        for path in self.out.glob("pending_update*.npz"):
            if path.name != named:
                path.unlink(missing_ok=True)

    def _settled(self, pending: PendingUpdate) -> None:
        """``pending`` needs no more sending (a version contains it, or it can never count):
        the checkpoint stops naming it (nothing else of the committed state changes), then its
        file goes."""
        saved = self._saved
        if saved is not None and saved.pending is not None and saved.pending.id == pending.id:
            saved = replace(saved, pending=None)
            save_state(self.ckpt, saved)
            self._saved = saved
            self._remove_spare_updates()

    def record_completion(self) -> None:
        """Checkpoint that the run is complete, its final model saved (call after writing
        ``model.npz``): a later ``fedclient run`` evaluates it without contacting the server.
        No update is pending any more; their files go after the commit."""
        self.state = replace(self.state, pending=None, final_version=self.final_version)
        self._checkpoint()

    def final_model(self) -> Weights:
        """The final model of a run the checkpoint records as complete (``model.npz``)."""
        path = self.out / "model.npz"
        try:
            return load_model(path)
        except ValueError as exc:
            raise ValueError(
                f"{exc}. The checkpoint {self.ckpt} says the run is complete (final version "
                f"{self.state.final_version}) with its model in that file: put it back, or "
                f"move {self.ckpt} away to download the final model again"
            ) from exc

    def _capabilities(self) -> dict[str, str]:
        """What the robot reports at join: its bridge and learner, and the entries of the
        capabilities file (the last good ones while it cannot be read; logged once)."""
        path = self.cfg.capabilities_path
        if path is not None:
            try:
                self._facts = read_capabilities(path)
                self._facts_error = ""
            except ValueError as exc:
                if str(exc) != self._facts_error:
                    log.warning("%s; still reporting %s", exc, self._facts or "nothing")
                self._facts_error = str(exc)
        return {"bridge": self.cfg.bridge_type, "learner": self.cfg.learner_type, **self._facts}

    async def _report_changes(self, client: FederationClient) -> None:
        """Join again if the capabilities file says something new (the robot docked, its
        battery ran low or recharged); at most once per ``REPORT_INTERVAL`` seconds."""
        if self.cfg.capabilities_path is None:
            return
        current = self._capabilities()
        if current == client.capabilities:
            return
        if time.monotonic() - self._reported_at < REPORT_INTERVAL:
            return  # (the next check reports it)
        changed = {k: v for k, v in current.items() if client.capabilities.get(k) != v}
        gone = sorted(set(client.capabilities) - set(current))
        log.info("reporting to the server: %s%s", changed, f", no more {gone}" if gone else "")
        self._reported_at = time.monotonic()
        await client.report(current)

    def _tell_operators(self, federation: str, **values: object) -> None:
        """Put the robot's federation state in its bridge's status (a ROS 2 bridge publishes
        it on diagnostics); an environment without a bridge is left alone."""
        bridge = getattr(self.env.unwrapped, "bridge", None)
        if bridge is not None:
            bridge.annotate(federation=federation, round=self.state.round, **values)

    async def _push_pending(
        self, client: FederationClient, *, then_pull: bool = False, resent: bool = False
    ) -> bool:
        """Send the update recorded in the checkpoint; False once the run is complete.

        ``then_pull`` (synchronous runs): the same call long-polls for the version after
        the update's base (one call per round instead of two); a version that comes back is
        kept for :meth:`_wait_for_model`, as is the :class:`LeftOut` that comes instead of
        its weights when its round leaves this robot out. ``resent``: the server's status said
        it no longer holds the (acknowledged) update."""
        pending = self.state.pending
        if pending is None:
            return True
        try:
            weights = load_model(self.out / pending.file)
        except ValueError as exc:
            raise ValueError(
                f"{exc}. The checkpoint {self.ckpt} names it as update {pending.id} (trained on "
                f"version {pending.base}), still to send: put the file back, or move "
                f"{self.ckpt} away to start this robot afresh"
            ) from exc
        try:
            if then_pull:  # (the call lasts until the round closes, or status_poll)
                self._tell_operators("waiting for the server", model_version=pending.base)
                result, following = await client.push_and_pull(
                    weights,
                    base_version=pending.base,
                    num_samples=pending.samples,
                    metrics=pending.metrics,
                    update_id=pending.id,
                    wait=self.cfg.server.status_poll,
                    only_if_selected=True,  # a robot the next round leaves out needs no weights
                )
                self._following = following
            else:
                result = await client.push(
                    weights,
                    base_version=pending.base,
                    num_samples=pending.samples,
                    metrics=pending.metrics,
                    update_id=pending.id,
                )
            log.info(
                "round %d: pushed update on version %d (%s)",
                result.round,
                pending.base,
                result.message,
            )
            if 0 < result.round <= result.global_version or (resent and result.duplicate):
                # its synchronous round has closed (this upload closed it: the answer is the
                # version it went into), or the server, said to no longer hold it, has it
                # after all (it went into a version): nothing more to watch, nor send again
                self._sent = None
                self._settled(pending)
            else:
                self._sent = (pending, result.global_version)
        except StaleUpdateError as exc:
            log.warning("update on version %d missed its round: %s", pending.base, exc)
            self._settled(pending)  # (it never counts: a restart need not send it again)
        except (DuplicateUpdateError, OutOfOrderError) as exc:
            # another update of this robot already counts for the round, or the server moved
            # on: drop this one (checkpointed, so a restart does not send it again), carry on
            log.warning("the server did not take the update on version %d: %s", pending.base, exc)
            self._drop_pending()
        except InvalidRequestError as exc:
            # this robot produced an update the server refuses (NaN, wrong tensors): a fault
            # to report, not to repeat; it is dropped first, so a restart trains afresh
            # instead of sending it again and failing again (no crash loop)
            log.error("the server refused the update on version %d: %s", pending.base, exc)
            self._drop_pending()
            raise
        except RunCompleteError:
            return False
        finally:
            self.state = replace(self.state, pending=None)
        return True

    def _drop_pending(self) -> None:
        self.state = replace(self.state, pending=None)
        self._checkpoint()  # (then the update's file goes)

    def _usable(self, model: GlobalModel) -> Weights | None:
        """The model's weights if they pass the check; None (logged) if refused."""
        problem = self.check.problem(model.weights)
        if problem is None:
            return as_weights(model.weights)
        log.error(
            "refusing global model version %d (%s); keeping the last good model",
            model.version,
            problem,
        )
        self._tell_operators("refused a global model", model_version=model.version)
        return None

    async def run(self) -> Weights:
        """The federated loop; returns the final global weights."""
        async with self.client() as client:
            info = await client.join()
            log.info(
                "joined %s: strategy=%s rounds=%d mode=%s",
                self.cfg.server.address,
                info.strategy,
                info.rounds,
                "sync" if info.synchronous else "async",
            )
            mu = info.strategy_config.get("proximal_mu", 0.0)
            if mu > 0 and not isinstance(self.learner, ProximalLearner):
                raise ValueError(
                    f"the server's strategy {info.strategy!r} asks for FedProx "
                    f"(proximal_mu={mu}), which learner {self.cfg.learner_type!r} does not support"
                )
            self._tell_operators("joined", server=self.cfg.server.address, rounds=info.rounds)
            while await self._push_pending(client, then_pull=info.synchronous):
                await self._report_changes(client)
                # (no global model yet: the operator's initial model is awaited here)
                after = self.state.held_version if info.synchronous else -1
                self._tell_operators("waiting for the server", model_version=after)
                # (synchronous: a version whose round leaves this robot out comes without
                # its weights, as LeftOut, and the wait goes on for one that selects it)
                found = await self._wait_for_model(client, after, sampled=info.synchronous)
                if info.synchronous or isinstance(found, LeftOut):
                    model = await self._await_selection(client, found)
                else:
                    model = found
                if model.run_complete:
                    return await self._finish(client, model.version, model.weights)
                if not info.synchronous and model.version == self.state.trained_on:
                    model = await self._wait_for_weights(client, model.version)
                    if model.run_complete:
                        return await self._finish(client, model.version, model.weights)
                weights = self._usable(model)
                if weights is None:  # sit this version out; wait for the next one
                    self.state = replace(
                        self.state, held_version=model.version, trained_on=model.version
                    )
                    continue
                await self._train_watched(client, model.version, weights, mu)
            final = await client.wait_for_model(-1)
            return await self._finish(client, final.version, final.weights)

    async def _wait_for_weights(self, client: FederationClient, after: int) -> GlobalModel:
        found = await self._wait_for_model(client, after, sampled=False)
        if isinstance(found, LeftOut):  # (not asked for: only_if_selected was off)
            raise TypeError("a download without only_if_selected answered LeftOut")
        return found

    async def _wait_for_model(
        self, client: FederationClient, after: int, *, sampled: bool
    ) -> GlobalModel | LeftOut:
        """``client.wait_for_model(after)``, making sure meanwhile that the server still holds
        the last acknowledged update until a version after its acknowledgement appears.

        ``sampled``: the weights only if the version's round selects this robot (or it is
        the final model); otherwise :class:`LeftOut` names it (see ``pull_if_selected``)."""
        found, self._following = self._following, None
        if found is not None and found.version > after:
            if self._sent is not None and found.version > self._sent[1]:
                self._committed()
            return found
        while self._sent is not None:
            pending, acked = self._sent
            found = await self._pull(client, after, self.cfg.server.status_poll, sampled)
            if found is not None:
                if found.version > acked:
                    self._committed()
                return found
            status = await client.status()
            if status.global_version > acked or status.state == "complete":
                self._committed()  # committed with a version (or the run is over)
            elif not status.reported_this_round:
                log.warning(
                    "the server no longer holds update %s on version %d (restarted after a "
                    "power cut?); sending it again",
                    pending.id,
                    pending.base,
                )
                self._sent = None
                self.state = replace(self.state, pending=pending)
                # (sets _sent again once acknowledged, unless the server had it after all)
                await self._push_pending(client, resent=True)
        while (found := await self._pull(client, after, _SELECTION_POLL, sampled)) is None:
            pass
        return found

    def _committed(self) -> None:
        """The watched update is in a published version: stop watching it, and the
        checkpoint stops naming it."""
        if self._sent is not None:
            pending, _ = self._sent
            self._sent = None
            self._settled(pending)

    async def _pull(
        self, client: FederationClient, after: int, wait: float, sampled: bool
    ) -> GlobalModel | LeftOut | None:
        """One long-poll (``pull_if_selected`` if ``sampled``), the capabilities file read
        every ``CAPABILITIES_CHECK`` seconds meanwhile and a change reported: a robot that
        leaves its dock while it waits becomes available to the server then, not at the end
        of a 20 s long-poll."""
        if sampled:
            call = client.pull_if_selected(after, wait=wait)
        else:
            call = client.pull(after, wait=wait)
        if self.cfg.capabilities_path is None:
            return await call
        pull = asyncio.ensure_future(call)
        try:
            while not (await asyncio.wait({pull}, timeout=CAPABILITIES_CHECK))[0]:
                await self._report_changes(client)
            return pull.result()
        finally:
            if not pull.done():
                pull.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await pull

    async def _await_selection(
        self, client: FederationClient, model: GlobalModel | LeftOut
    ) -> GlobalModel:
        """``model`` if this robot may train on it; if the server sampled the round it opens
        without this robot (or ``model`` is a :class:`LeftOut`: a version whose weights were
        not sent for that reason), the first later version that selects it (or the final
        model), waited for in long-polls of ``_SELECTION_POLL`` seconds. A server that does
        not sample says ``not_selected = false``: one status call per round."""
        told = -1
        known = model.version  # the newest version known to exist (its weights maybe not here)
        held = model if isinstance(model, GlobalModel) else None
        while held is None or not held.run_complete:
            status = await client.status()
            if not status.registered:  # (expired while it waited): back into the pool
                await client.join()
                status = await client.status()
            current = status.global_version
            target = held.version if held is not None else known
            if not status.not_selected and current >= target:
                if held is not None and current == held.version:
                    if status.cohort_size and await self._unavailable_though_drawn(client, current):
                        continue  # (reported, or waiting to: the server takes it out)
                    return held
                # selected for a version not held (a newer one, or the left-out one's round
                # refilled with this robot)
                newer = await client.pull(target if held is not None else target - 1)
                if newer is not None:
                    held, known = newer, max(known, newer.version)
                continue
            if status.not_selected:
                known = max(known, current)
                if told != current:
                    told = current
                    log.info(  # (in synchronous mode version v opens round v + 1)
                        "round %d: not selected (the server samples %d robots per round); "
                        "waiting for version %d",
                        current + 1,
                        status.cohort_size,
                        current + 1,
                    )
                    self._tell_operators("not selected: waiting", model_version=current)
            # the next version's weights only if its round selects this robot (or it is the
            # final model): robots left out download nothing
            answer = await self._pull(client, known, _SELECTION_POLL, True)
            await self._report_changes(client)
            if isinstance(answer, LeftOut):
                known = answer.version
            elif answer is not None:
                held = answer
                known = max(known, held.version)
        return held

    async def _unavailable_though_drawn(self, client: FederationClient, version: int) -> bool:
        """A sampled round drew this robot: whether its capabilities file says now that it
        is docked or not available (the server drew it on what it reported before). If so,
        it reports that as soon as ``REPORT_INTERVAL`` allows (waiting for it here) and
        returns True: it must not drive for this round, and the server gives the place to
        another robot once the report arrives. The battery is the server's to judge (its
        ``min_battery``); a value the server would refuse is left to it as well."""
        try:
            why = unavailable_reason(self._capabilities(), 0.0)
        except ValueError:
            return False
        if why is None:
            return False
        if self._drawn_while_unavailable != version:
            self._drawn_while_unavailable = version
            log.warning(  # (in synchronous mode version v opens round v + 1)
                "round %d: drawn while the capabilities file says %s: not training; "
                "reporting it to the server",
                version + 1,
                why,
            )
            self._tell_operators(f"{why}: not training")
        wait = REPORT_INTERVAL - (time.monotonic() - self._reported_at)
        await asyncio.sleep(max(wait, self.cfg.server.status_poll))
        await self._report_changes(client)
        return True

    async def _finish(
        self, client: FederationClient, version: int, weights: Mapping[str, Any]
    ) -> Weights:
        """Leave the completed run; its final model is ``weights`` (version ``version``), or
        the robot's own if that fails the check (said in the log)."""
        self.final_version = version
        await client.leave("run complete")
        self._tell_operators("run complete", model_version=version)
        problem = self.check.problem(weights)
        if problem is None:
            return as_weights(weights)
        log.error(
            "refusing the final model, version %d (%s); keeping the last good model",
            version,
            problem,
        )
        return self.learner.get_weights()

    async def _train_watched(
        self, client: FederationClient, version: int, weights: Weights, mu: float
    ) -> None:
        """Train a round in a thread while polling the server; abandon it if the run ends, and
        end it unrecorded at the next episode if this coroutine is interrupted."""
        stop, interrupt = threading.Event(), threading.Event()
        watcher = asyncio.create_task(self._watch_completion(client, stop))
        try:
            await asyncio.to_thread(self._train_round, version, weights, mu, stop, interrupt)
        except BaseException:  # (cancelled by Ctrl-C or at shutdown; SIGTERM's exception)
            # the worker thread cannot be cancelled: it ends at the next episode, recording
            # nothing (the round is not done: a restart trains it again)
            interrupt.set()
            raise
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher

    async def _watch_completion(self, client: FederationClient, stop: threading.Event) -> None:
        poll = self.cfg.server.status_poll
        while True:
            await asyncio.sleep(poll)
            try:
                status = await client.status()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # the push after training reports real trouble
                log.debug("status poll failed: %s", exc)
                continue
            if status.state == "complete":
                log.info(
                    "the run completed at version %d; abandoning this round", status.global_version
                )
                stop.set()
                return

    def _train_round(
        self,
        version: int,
        weights: Weights,
        mu: float,
        stop: threading.Event | None = None,
        interrupt: threading.Event | None = None,
    ) -> None:
        """Train E episodes from the global model and record the update (checkpointed).

        If ``stop`` is set meanwhile (the run completed), the round ends early with no update:
        its episodes are logged and the checkpoint keeps no pending push. If ``interrupt`` is
        set (the robot is stopping), it ends early too, its episodes logged, and nothing of it
        is recorded: the checkpoint still says what it said before the round."""
        cfg, learner = self.cfg, self.learner
        learner.set_weights(weights)
        if isinstance(learner, ProximalLearner):
            learner.set_proximal_anchor(weights if mu > 0 else None, mu)
        self.state = replace(self.state, round=self.state.round + 1)
        round_ = self.state.round
        self._tell_operators("training", model_version=version)
        progress = Progress(
            cfg.robot.id,
            cfg.train.episodes_per_round,
            every=cfg.train.progress_every,
            round_=round_,
            context=f"round={round_} base=v{version}",
            observer=self.hooks.progress,
        )
        self.log.federation({"round": round_, "model_version": version})
        train_env = (
            self.train_env if interrupt is None else _Interruptible(self.train_env, interrupt)
        )
        try:
            records = learner.train(
                train_env,
                episodes=cfg.train.episodes_per_round,
                seed=cfg.robot.round_seed(round_),
                on_episode=_watched(progress, self.log, round_, stop, interrupt),
            )
        except RoundInterrupted as interrupted:
            # (its episodes are not committed to train.jsonl either: the restart trains the
            # round again, and the log must count the episodes the checkpoint does)
            self.state = replace(self.state, round=round_ - 1)
            log.info(
                "round %d interrupted after %d whole episodes; not recorded: a restart trains "
                "on version %d again",
                round_,
                len(interrupted.records),
                version,
            )
            return
        except RoundAbandoned as abandoned:
            self.log.append(abandoned.records, round_)
            self.state = replace(self.state, held_version=version, pending=None)
            self._checkpoint()
            return
        finally:
            progress.close()
        self.log.append(records, round_)
        stats = summarize(records)
        update_id = uuid.uuid4().hex
        file = update_file(update_id)  # (a new file: the checkpoint's update stays whole)
        save_model(self.out / file, self.hooks.update(learner.get_weights(), weights))
        pending = PendingUpdate(
            id=update_id,
            file=file,
            base=version,
            samples=int(sum(r.steps for r in records)),
            metrics={
                "mean_return": stats["mean_return"],
                "success_rate": stats["success_rate"],
                **learner.metrics(),
            },
        )
        self.state = replace(self.state, held_version=version, trained_on=version, pending=pending)
        self._checkpoint()


def run_federated(
    cfg: RobotConfig, out: Path, eval_episodes: int, hooks: Hooks | None = None
) -> dict[str, float]:
    """``fedclient run``: the federated loop, then a greedy evaluation of the final model."""
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(cfg)
    loop: FederatedRun | None = None
    try:
        loop = FederatedRun(cfg, out, env, hooks)
        # the options in effect: a resumed learner keeps its checkpoint's (it warned of others)
        effective = getattr(loop.learner, "config", cfg.learner)
        learner_options = {"type": cfg.learner_type, **dataclasses.asdict(effective)}
        (out / "run_config.json").write_text(
            json.dumps(
                {"robot": dataclasses.asdict(cfg.robot), "learner": learner_options},
                indent=2,
                default=str,
            )
        )
        if loop.state.final_version is None:
            final = asyncio.run(loop.run())
            loop.learner.set_weights(final)
            save_model(out / "model.npz", final)
            save_model_card(out / "model.json", cfg, env)
            loop.record_completion()
        else:
            log.info(
                "the run is already complete (final version %d, %s); evaluating its final "
                "model again without contacting the server (to join a new run, move %s away)",
                loop.state.final_version,
                out / "model.npz",
                loop.ckpt,
            )
            final = loop.final_model()
            loop.learner.set_weights(final)
        return run_evaluation(
            cfg, loop.learner, out, eval_episodes, env=env, log=loop.log, hooks=loop.hooks
        )
    finally:
        if loop is not None:
            loop.log.close()
        env.close()
