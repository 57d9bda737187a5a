"""What the ``fedclient`` commands do: local training, the federated loop, evaluation.

Output directory of a robot (``[robot].out`` or ``--out``)::

    model.npz          the final model (named float32 arrays; np.load(..., allow_pickle=False))
    train.jsonl        one line per training episode: round, episode, return, steps, outcome, eps
    eval.jsonl         one line per evaluation episode: episode, reward, steps, outcome
    eval_summary.json  mean return / steps, success, collision and timeout rates
    checkpoint/        the learner and the robot's place in the federation (resume after a crash)

The federated loop (``run_federated``): join, pull the global model, train E local episodes,
push the update, wait for the next global version, until the server says the run is complete;
then evaluate the final global model. A checkpoint is written after each round's training and
before the push, with the update's id, so a robot that restarts re-sends the same update (the
server counts it once) instead of training the round again.

While a robot trains, it asks the server's status every ``[server].status_poll`` seconds. If
the run completes meanwhile (asynchronous strategies finish on the fast robots' updates; a
synchronous round may close at its deadline without a straggler), the robot abandons its
round at the next episode boundary instead of finishing training nobody will aggregate, and
goes straight to the final model. The episodes it did are still logged in ``train.jsonl``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fedclient.client import (
    DuplicateUpdateError,
    FederationClient,
    GlobalModel,
    InvalidRequestError,
    OutOfOrderError,
    RetryPolicy,
    RunCompleteError,
    StaleUpdateError,
)
from fedclient.config import RobotConfig
from fedclient.learner import (
    DQNAgent,
    EpisodeRecord,
    checkpoint_exists,
    evaluate,
    load_checkpoint,
    save_checkpoint,
    train,
)
from fedclient.model_check import ModelCheck
from fedclient.progress import Progress

log = logging.getLogger("fedclient")
Weights = dict[str, npt.NDArray[np.float32]]
EVAL_SEED_OFFSET = 1_000_003
"""Evaluation episodes are seeded away from training so the two never share a start."""


def make_env(cfg: RobotConfig) -> Any:
    """The navigation task on the configured bridge."""
    from fedclient.task import NavigationEnv

    if cfg.bridge_type == "sim":
        return NavigationEnv(config=cfg.task, bridge_options=dict(cfg.bridge_options))
    from bridges import make_bridge

    bridge = make_bridge(cfg.bridge_type, **cfg.bridge_options)
    return NavigationEnv(bridge, config=cfg.task, owns_bridge=True)  # close() stops the base


def save_model(path: Path, weights: Mapping[str, npt.NDArray[Any]]) -> None:
    """Write named arrays as ``.npz`` durably: temp file, fsync, rename, fsync the directory
    (the checkpoint that names a pending update is written after it, so after a power cut
    the update it names exists whole)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **weights)  # type: ignore[arg-type]
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def as_weights(arrays: Mapping[str, npt.NDArray[Any]]) -> Weights:
    """Named float32 arrays (what the learner takes) from any received mapping."""
    return {name: np.asarray(a, dtype=np.float32) for name, a in arrays.items()}


def load_model(path: Path) -> Weights:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: np.asarray(data[name], dtype=np.float32) for name in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read model: {exc}") from exc


def _append_jsonl(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")


def _train_rows(records: Sequence[EpisodeRecord], round_: int) -> list[dict[str, Any]]:
    return [
        {
            "round": round_,
            "episode": r.episode,
            "return": r.total_return,
            "steps": r.steps,
            "outcome": r.outcome,
            "epsilon": r.epsilon,
        }
        for r in records
    ]


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Mean return and steps, and the rate of each outcome (goal / collision / timeout)."""
    n = max(len(records), 1)
    out = {
        "episodes": float(len(records)),
        "mean_return": sum(r.total_return for r in records) / n,
        "mean_steps": sum(r.steps for r in records) / n,
    }
    outcomes = [_outcome(r) for r in records]
    for outcome, key in (("goal", "success"), ("collision", "collision"), ("timeout", "timeout")):
        out[f"{key}_rate"] = outcomes.count(outcome) / n
    return out


def _outcome(record: EpisodeRecord) -> str:
    """The episode's outcome; an episode cut by a step limit without one is a timeout."""
    return record.outcome or "timeout"


def run_evaluation(
    cfg: RobotConfig, agent: DQNAgent, out: Path, episodes: int, env: Any | None = None
) -> dict[str, float]:
    """Greedy evaluation; writes eval.jsonl and eval_summary.json; returns the summary."""
    own = env is None
    env = make_env(cfg) if env is None else env
    try:
        records = evaluate(
            env,
            agent,
            episodes,
            max_steps=cfg.train.eval_max_steps,
            seed=cfg.robot.seed + EVAL_SEED_OFFSET,
        )
    finally:
        if own:
            env.close()
    (out / "eval.jsonl").unlink(missing_ok=True)
    _append_jsonl(
        out / "eval.jsonl",
        [
            {
                "agent": cfg.robot.id,
                "episode": r.episode,
                "reward": r.total_return,
                "steps": r.steps,
                "outcome": _outcome(r),
            }
            for r in records
        ],
    )
    summary = summarize(records)
    (out / "eval_summary.json").write_text(json.dumps({"agent": cfg.robot.id, **summary}, indent=2))
    return summary


class RoundAbandoned(Exception):
    """The run completed while this robot was training; ``records`` are the episodes done."""

    def __init__(self, records: Sequence[EpisodeRecord]) -> None:
        super().__init__(f"run complete after {len(records)} episodes of this round")
        self.records = list(records)


def _delay(cfg: RobotConfig, progress: Progress, stop: threading.Event | None = None) -> Any:
    """Episode callback adding the configured straggler delay, then reporting progress.

    With ``stop``, raises :class:`RoundAbandoned` after the first episode that ends once
    ``stop`` is set (the sleep of a straggler's delay is cut short by it too)."""
    delay = cfg.robot.episode_delay

    def on_episode(record: EpisodeRecord, records: Sequence[EpisodeRecord]) -> None:
        if delay:
            if stop is None:
                time.sleep(delay)
            else:
                stop.wait(delay)
        progress.on_episode(record, records)
        if stop is not None and stop.is_set():
            raise RoundAbandoned(records)

    return on_episode


def train_local(
    cfg: RobotConfig,
    out: Path,
    *,
    env: Any,
    episodes: int | None,
    steps: int | None,
    eval_episodes: int,
) -> dict[str, float]:
    """``fedclient train``: train without a server, save the model, evaluate it."""
    agent = DQNAgent.for_env(env, cfg.learner)
    progress = Progress(cfg.robot.id, episodes, every=cfg.train.progress_every)
    (out / "train.jsonl").unlink(missing_ok=True)
    try:
        records = train(
            env,
            agent,
            episodes=episodes,
            steps=steps,
            seed=cfg.robot.seed,
            on_episode=_delay(cfg, progress),
        )
    finally:
        progress.close()
    _append_jsonl(out / "train.jsonl", _train_rows(records, 0))
    save_model(out / "model.npz", agent.get_weights())
    return run_evaluation(cfg, agent, out, eval_episodes, env=env)


def _attack(
    cfg: RobotConfig, weights: Weights, base: Weights, rng: np.random.Generator, fresh: Weights
) -> Weights:
    """The update a Byzantine robot sends instead of its honest ``weights``."""
    kind, scale = cfg.robot.attack, cfg.robot.attack_scale
    if kind == "none":
        return weights
    out: Weights = {}
    for name, w in weights.items():
        delta = w - base[name]
        if kind == "sign_flip":
            out[name] = base[name] - delta
        elif kind == "scale":
            out[name] = base[name] + scale * delta
        elif kind == "noise":
            std = float(np.std(delta)) or 1e-3
            out[name] = w + rng.normal(0.0, scale * std, size=w.shape).astype(np.float32)
        elif kind == "nan":
            out[name] = np.full_like(w, np.nan)
        else:  # "random": a freshly initialised network
            out[name] = fresh[name]
    return out


class FederatedRun:
    """State of one robot's federated run (see the module docstring)."""

    def __init__(self, cfg: RobotConfig, out: Path, env: Any) -> None:
        self.cfg = cfg
        self.out = out
        self.env = env
        self.ckpt = out / "checkpoint"
        self.rng = np.random.default_rng(cfg.robot.seed)
        if checkpoint_exists(self.ckpt):
            restored = load_checkpoint(self.ckpt)
            self.agent = restored.agent
            self.meta: dict[str, Any] = dict(restored.metadata.get("federation", {}))
            log.info("resuming from %s: %s", self.ckpt, self.meta)
        else:
            self.agent = DQNAgent.for_env(env, cfg.learner)
            self.meta = {"held_version": -1, "round": 0, "pending": None}
            (out / "train.jsonl").unlink(missing_ok=True)
        self.fresh = DQNAgent.for_env(env, cfg.learner).get_weights()
        self.check = ModelCheck(env, self.agent, seed=cfg.robot.seed)

    def client(self) -> FederationClient:
        s = self.cfg.server
        return FederationClient(
            s.address,
            self.cfg.robot.id,
            capabilities={
                "bridge": self.cfg.bridge_type,
                "learner": "ddqn",
                "attack": self.cfg.robot.attack,
            },
            retry=RetryPolicy(max_elapsed=s.retry_max_elapsed),
            call_timeout=s.call_timeout,
            credentials=self.cfg.credentials(),
            max_model_bytes=2 * self.check.expected_bytes + 4096,
        )

    def _checkpoint(self) -> None:
        save_checkpoint(self.agent, self.ckpt, metadata={"federation": self.meta})

    async def _push_pending(self, client: FederationClient) -> bool:
        """Send the update recorded in the checkpoint; False once the run is complete."""
        pending = self.meta["pending"]
        if pending is None:
            return True
        weights = load_model(self.out / "pending_update.npz")
        try:
            result = await client.push(
                weights,
                base_version=pending["base"],
                num_samples=pending["samples"],
                metrics=pending["metrics"],
                update_id=pending["id"],
            )
            log.info(
                "round %d: pushed update on version %d (%s)",
                result.round,
                pending["base"],
                result.message,
            )
        except StaleUpdateError as exc:
            log.warning("update on version %d missed its round: %s", pending["base"], exc)
        except (DuplicateUpdateError, InvalidRequestError, OutOfOrderError) as exc:
            # not this update's to retry: another update already counts for the round, or the
            # server cannot take it; drop it (and say why) instead of failing on every restart
            log.error("the server refused the update on version %d: %s", pending["base"], exc)
            self.meta["pending"] = None
            self._checkpoint()
        except RunCompleteError:
            return False
        finally:
            self.meta["pending"] = None
        return True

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
        return None

    def _final(self, model: GlobalModel) -> Weights:
        weights = self._usable(model)
        return self.agent.get_weights() if weights is None else weights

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
            while await self._push_pending(client):
                # (no global model yet: the operator's initial model is awaited here)
                after = self.meta["held_version"] if info.synchronous else -1
                model = await client.wait_for_model(after)
                if model.run_complete:
                    await client.leave("run complete")
                    return self._final(model)
                if not info.synchronous and model.version == self.meta.get("trained_on"):
                    model = await client.wait_for_model(model.version, timeout=None)
                    if model.run_complete:
                        await client.leave("run complete")
                        return self._final(model)
                weights = self._usable(model)
                if weights is None:  # sit this version out; wait for the next one
                    self.meta.update(held_version=model.version, trained_on=model.version)
                    continue
                await self._train_watched(client, model.version, weights, mu)
            final = await client.wait_for_model(-1)
            await client.leave("run complete")
            return self._final(final)

    async def _train_watched(
        self, client: FederationClient, version: int, weights: Weights, mu: float
    ) -> None:
        """Train a round in a thread while polling the server; abandon it if the run ends."""
        stop = threading.Event()
        watcher = asyncio.create_task(self._watch_completion(client, stop))
        try:
            await asyncio.to_thread(self._train_round, version, weights, mu, stop)
        except asyncio.CancelledError:
            stop.set()  # the worker thread cannot be cancelled: end it at the next episode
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
        self, version: int, weights: Weights, mu: float, stop: threading.Event | None = None
    ) -> None:
        """Train E episodes from the global model and record the update (checkpointed).

        If ``stop`` is set meanwhile (the run completed), the round ends early with no update:
        its episodes are logged and the checkpoint keeps no pending push."""
        cfg = self.cfg
        self.agent.set_weights(weights)
        self.agent.set_proximal_anchor(weights if mu > 0 else None, mu)
        self.meta["round"] += 1
        progress = Progress(
            cfg.robot.id, cfg.train.episodes_per_round, every=cfg.train.progress_every
        )
        progress.context = f"round={self.meta['round']} base=v{version}"
        first = self.meta["round"] == 1
        try:
            records = train(
                self.env,
                self.agent,
                episodes=cfg.train.episodes_per_round,
                seed=cfg.robot.seed if first else None,
                on_episode=_delay(cfg, progress, stop),
            )
        except RoundAbandoned as abandoned:
            _append_jsonl(
                self.out / "train.jsonl", _train_rows(abandoned.records, self.meta["round"])
            )
            self.meta.update(held_version=version, pending=None)
            self._checkpoint()
            return
        finally:
            progress.close()
        _append_jsonl(self.out / "train.jsonl", _train_rows(records, self.meta["round"]))
        stats = summarize(records)
        sent = _attack(cfg, self.agent.get_weights(), weights, self.rng, self.fresh)
        save_model(self.out / "pending_update.npz", sent)
        self.meta.update(
            held_version=version,
            trained_on=version,
            pending={
                "id": uuid.uuid4().hex,
                "base": version,
                "samples": int(sum(r.steps for r in records)),
                "metrics": {
                    "mean_return": stats["mean_return"],
                    "success_rate": stats["success_rate"],
                    "epsilon": self.agent.epsilon,
                },
            },
        )
        self._checkpoint()


def run_federated(cfg: RobotConfig, out: Path, eval_episodes: int) -> dict[str, float]:
    """``fedclient run``: the federated loop, then a greedy evaluation of the final model."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "run_config.json").write_text(
        json.dumps(
            {"robot": asdict(cfg.robot), "learner": cfg.learner.to_dict()}, indent=2, default=str
        )
    )
    env = make_env(cfg)
    try:
        runner = FederatedRun(cfg, out, env)
        final = asyncio.run(runner.run())
        runner.agent.set_weights(final)
        save_model(out / "model.npz", final)
        (out / "pending_update.npz").unlink(missing_ok=True)
        return run_evaluation(cfg, runner.agent, out, eval_episodes, env=env)
    finally:
        env.close()
