"""The Ray backend: every robot a Ray actor, placed anywhere on a cluster.

fedsim connects to the cluster at ``--ray-address`` (or starts a local Ray instance of its
own, stopped when it ends) and runs the federation servers where it runs, bound to the
address the cluster knows this node by (``--server-host`` to choose another), which the
robots are told; they speak TLS to it (a certificate fedsim makes for that address) and each
authenticates with its own token, both shipped with its job (``fedsim.provision``). Each
robot job is an actor reserving ``--robot-cpus`` CPUs, spread over the nodes; on its node it
runs the job's processes in a copy of the files the job needs (``fedsim.backends.ray_node``).
fedsim polls every actor: the logs grow in the results directory as the robots write them,
and the outputs come back whenever they change (at most every :data:`SYNC_EVERY` seconds)
and when the robot ends, whichever node ran it.

An actor that dies (killed, its node lost, or by Ray's memory monitor) or stops answering
is reported and replaced, at most ``--robot-restarts`` times per robot: on the same node
when it is still there (the robot resumes from its checkpoint in the directory it left),
otherwise anywhere with fedsim's copy of its outputs. A robot's own failure (a non-zero
exit) is not retried, as with processes. ``ray.json`` in each configuration's directory
records which node ran each attempt and how it ended. On Ctrl-C, a failure or the end of a
batch every actor is stopped, its robot first.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import ray
from ray.exceptions import (
    ActorUnavailableError,
    GetTimeoutError,
    NodeDiedError,
    OutOfMemoryError,
    RayActorError,
    RayError,
    WorkerCrashedError,
)
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from fedsim.backends import RayOptions
from fedsim.backends.base import Backend, Job, Started
from fedsim.backends.ray_node import RobotNode
from fedsim.backends.transfer import pack, unpack

WAIT = 0.2
"""How long one poll of the actors waits for their answers."""
SYNC_EVERY = 2.0
PLACEMENT_TIMEOUT = 300.0
"""A robot whose actor no node has started by then fails the run (never a hang)."""
UNRESPONSIVE = 60.0
"""An actor that has not answered a poll for this long is taken for dead."""
CALL_TIMEOUT = 60.0
LOCAL_OBJECT_STORE = 256 * 2**20
ACTOR_DEATHS = (RayActorError, OutOfMemoryError, WorkerCrashedError, NodeDiedError)
"""What a call of a dead actor raises: its process or node died, or Ray's memory monitor
killed it (a robot is then restarted like any other whose actor died)."""


class _RobotActor(RobotNode):
    """:class:`RobotNode`, telling where it runs."""

    def node_id(self) -> str:
        node: str = ray.get_runtime_context().get_node_id()
        return node

    def start(
        self, inputs: bytes, outputs: bytes, previous: tuple[str, str] | None = None
    ) -> dict[str, object]:
        where = super().start(inputs, outputs, previous)
        return {**where, "node_id": self.node_id(), "node_ip": ray.util.get_node_ip_address()}


RobotActor = ray.remote(max_restarts=0, max_task_retries=0)(_RobotActor)


@dataclass(eq=False)
class _Attempt:
    """One actor running a job."""

    actor: Any
    started_at: float
    start_ref: Any = None
    poll_ref: Any = None
    sent_at: float = 0.0
    where: dict[str, Any] = field(default_factory=dict)


class _Robot(Started):
    """A job on the cluster: its current attempt and what fedsim has of its files."""

    def __init__(self, job: Job) -> None:
        super().__init__(job)
        self.attempt: _Attempt | None = None
        self.attempts = 0
        self.code: int | None = None
        self.offsets: dict[str, int] = {}
        self.stamp = ""
        self.synced_at = 0.0
        self.synced: set[str] = set()
        self.history: list[dict[str, Any]] = []


def _robot(started: Started) -> _Robot:
    if not isinstance(started, _Robot):
        raise TypeError(f"{started.job.name} was not started by the Ray backend")
    return started


def _reason(exc: BaseException) -> str:
    """The first line of a Ray error, which says what happened."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class RayBackend(Backend):
    """Robots as Ray actors (see the module docstring)."""

    def __init__(self, options: RayOptions, robots: int = 1) -> None:
        """Connect to ``options.address`` or start a local instance large enough for
        ``robots`` robots at a time (their CPUs are reserved, not pinned: like processes,
        more robots than cores share them)."""
        self.options = options
        common: dict[str, Any] = {"log_to_driver": False, "logging_level": "WARNING"}
        try:
            if options.address is None:
                cpus = max(os.cpu_count() or 1, math.ceil(robots * options.robot_cpus))
                ray.init(
                    address="local",
                    num_cpus=cpus,
                    include_dashboard=False,
                    object_store_memory=LOCAL_OBJECT_STORE,
                    _node_ip_address="127.0.0.1",
                    **common,
                )
            else:
                ray.init(address=options.address, **common)
        except (ConnectionError, RuntimeError, ValueError, RayError) as exc:
            where = options.address or "a local instance"
            raise RuntimeError(f"Ray ({where}): {_reason(exc)}") from exc
        local = options.address is None
        node = "127.0.0.1" if local else ray.util.get_node_ip_address()
        self.server_host = options.server_host or node
        self.restarts = options.restarts > 0
        self.tls = True  # the robots may be on other machines: never plaintext
        self.in_place = False  # each job runs in a copy of its files on its node
        self.robots: list[_Robot] = []

    def capacity(self) -> int:
        return int(ray.cluster_resources().get("CPU", 0.0) // self.options.robot_cpus)

    def prepare(self, robots: int) -> None:
        need = robots * self.options.robot_cpus
        have = ray.cluster_resources().get("CPU", 0.0)
        if need > have:
            raise RuntimeError(
                f"this batch runs {robots} robots at a time, {need:g} CPUs at --robot-cpus "
                f"{self.options.robot_cpus:g}, but the Ray cluster has {have:g}: lower "
                "--robot-cpus or add nodes (a robot waiting for a CPU would stall its fleet)"
            )

    def start(self, job: Job) -> Started:
        robot = _Robot(job)
        for log in job.logs:
            (job.run_dir / log).parent.mkdir(parents=True, exist_ok=True)
            (job.run_dir / log).write_bytes(b"")
        self._spawn(robot, near=None)
        self.robots.append(robot)
        return robot

    def _spawn(self, robot: _Robot, near: dict[str, Any] | None) -> None:
        """Start an actor for ``robot``: spread over the cluster, or near an attempt that
        died (on its node if it is still there, adopting its directory)."""
        job = robot.job
        strategy: Any = "SPREAD"
        previous = None
        if near:
            strategy = NodeAffinitySchedulingStrategy(near["node_id"], soft=True)
            previous = (near["node_id"], near["workdir"])
        actor = RobotActor.options(
            num_cpus=self.options.robot_cpus, scheduling_strategy=strategy
        ).remote(job)
        restart = robot.attempts > 0
        outputs = pack(job.run_dir, job.outputs, exclude=job.logs) if restart else b""
        attempt = _Attempt(actor=actor, started_at=time.monotonic())
        attempt.start_ref = actor.start.remote(pack(job.run_dir, job.inputs), outputs, previous)
        robot.attempt = attempt
        robot.attempts += 1
        robot.history.append({"outcome": "starting"})
        self._record(robot)

    def poll(self, started: Sequence[Started]) -> list[int | None]:
        robots = [_robot(s) for s in started]
        waiting: dict[Any, _Robot] = {}
        for robot in robots:
            if robot.code is None and robot.attempt is not None:
                waiting[self._call(robot.attempt, robot)] = robot
        if waiting:
            ready, _ = ray.wait(list(waiting), num_returns=len(waiting), timeout=WAIT)
            for ref in ready:
                self._receive(waiting.pop(ref), ref)
            for robot in waiting.values():
                self._check_overdue(robot)
        return [robot.code for robot in robots]

    def _call(self, attempt: _Attempt, robot: _Robot) -> Any:
        """The call of ``attempt`` to wait for: its start, or else a poll (sent if none is
        outstanding)."""
        if attempt.start_ref is not None:
            return attempt.start_ref
        if attempt.poll_ref is None:
            attempt.poll_ref = attempt.actor.poll.remote(robot.offsets)
            attempt.sent_at = time.monotonic()
        return attempt.poll_ref

    def _receive(self, robot: _Robot, ref: Any) -> None:
        attempt = robot.attempt
        if attempt is None:
            return
        try:
            value = ray.get(ref)
        except ActorUnavailableError:  # for now: the next poll asks again
            attempt.poll_ref = None
            return
        except ACTOR_DEATHS as exc:
            self._died(robot, _reason(exc))
            return
        except RayError as exc:
            raise RuntimeError(f"{robot.job.label}: {robot.job.name}: {_reason(exc)}") from exc
        if ref is attempt.start_ref:
            attempt.start_ref = None
            attempt.where = value
            if not value["adopted"]:
                robot.offsets = {}
            robot.history[-1] = {**_where(value), "outcome": "running"}
            self._record(robot)
            return
        attempt.poll_ref = None
        code, chunks, stamp = value
        self._append_logs(robot, chunks)
        if code is not None:
            self._finish(robot, code)
        elif stamp != robot.stamp and time.monotonic() - robot.synced_at >= SYNC_EVERY:
            try:
                self._sync(robot)
            except (RayActorError, GetTimeoutError) as exc:
                self._died(robot, _reason(exc))
                return
            robot.stamp = stamp

    def _append_logs(self, robot: _Robot, chunks: dict[str, bytes]) -> None:
        for log, data in chunks.items():
            if data:
                with open(robot.job.run_dir / log, "ab") as fh:
                    fh.write(data)
                robot.offsets[log] = robot.offsets.get(log, 0) + len(data)

    def _sync(self, robot: _Robot, timeout: float = CALL_TIMEOUT) -> None:
        """Bring the robot's outputs back into the results directory (what an earlier sync
        brought and the robot has since removed is removed too)."""
        if robot.attempt is None:
            return
        data = ray.get(robot.attempt.actor.outputs.remote(), timeout=timeout)
        names = set(unpack(data, robot.job.run_dir))
        for gone in robot.synced - names:
            (robot.job.run_dir / gone).unlink(missing_ok=True)
        robot.synced = names
        robot.synced_at = time.monotonic()

    def _finish(self, robot: _Robot, code: int) -> None:
        """The robot's command exited: its last outputs, then its actor goes."""
        try:
            self._sync(robot)
        except RayError as exc:
            raise RuntimeError(
                f"{robot.job.label}: {robot.job.name} exited ({code}) but its outputs could "
                f"not be fetched: {_reason(exc)}"
            ) from exc
        robot.code = code
        robot.history[-1]["outcome"] = "finished" if code == 0 else f"exit code {code}"
        self._record(robot)
        self._retire([robot])

    def _retire(self, robots: Sequence[_Robot], timeout: float = CALL_TIMEOUT) -> None:
        """Close the robots' actors (their directories on the nodes go), then kill them."""
        actors = [r.attempt.actor for r in robots if r.attempt is not None]
        for robot in robots:
            robot.attempt = None
        closing = [actor.close.remote() for actor in actors]
        if closing:
            ray.wait(closing, num_returns=len(closing), timeout=timeout)
        for actor in actors:  # gone already, stuck or closed: killed all the same
            ray.kill(actor)

    def _check_overdue(self, robot: _Robot) -> None:
        attempt = robot.attempt
        if attempt is None:
            return
        now = time.monotonic()
        if attempt.start_ref is not None and now - attempt.started_at > PLACEMENT_TIMEOUT:
            raise RuntimeError(
                f"{robot.job.label}: {robot.job.name}: no Ray node started its actor within "
                f"{PLACEMENT_TIMEOUT:g} s (it asks for {self.options.robot_cpus:g} CPUs; "
                f"available: {ray.available_resources().get('CPU', 0.0):g})"
            )
        if attempt.poll_ref is not None and now - attempt.sent_at > UNRESPONSIVE:
            self._died(robot, f"its actor has not answered for {UNRESPONSIVE:g} s")

    def _died(self, robot: _Robot, reason: str) -> None:
        """Report a dead actor, then replace it or fail the run (``RuntimeError``)."""
        job, attempt = robot.job, robot.attempt
        where = attempt.where if attempt is not None else {}
        node = where.get("node_ip", "?")
        message = (
            f"its Ray actor on node {node} ({str(where.get('node_id', '?'))[:12]}) died: {reason}"
        )
        print(f"[{job.label}] {job.name}: {message}", file=sys.stderr, flush=True)
        with open(job.run_dir / job.command.log, "ab") as fh:
            fh.write(f"\nfedsim: {message}\n".encode())
        robot.history[-1] = {**_where(where), "outcome": f"died: {reason}"}
        self._record(robot)
        if attempt is not None:
            ray.kill(attempt.actor)
            robot.attempt = None
        if robot.attempts > self.options.restarts:
            raise RuntimeError(
                f"{job.label}: {job.name}: {message} (restarted "
                f"{robot.attempts - 1} of --robot-restarts {self.options.restarts} times)"
            )
        print(
            f"[{job.label}] {job.name}: restarting it ({robot.attempts} of "
            f"{self.options.restarts})",
            file=sys.stderr,
            flush=True,
        )
        self._spawn(robot, near=where or None)

    def _record(self, robot: _Robot) -> None:
        """``ray.json`` of the robot's configuration: where each attempt of each robot ran."""
        run_dir = robot.job.run_dir
        jobs = {r.job.name: r.history for r in [*self.robots, robot] if r.job.run_dir == run_dir}
        record = {
            "address": self.options.address or "local",
            "server_host": self.server_host,
            "robot_cpus": self.options.robot_cpus,
            "jobs": jobs,
        }
        (run_dir / "ray.json").write_text(json.dumps(record, indent=2))

    def stop_all(self) -> None:
        """Stop every robot still running: its processes first (their last log lines and
        outputs are fetched, bounded in time), then its actor."""
        live = [r for r in self.robots if r.attempt is not None and r.code is None]
        stops = {}
        for robot in live:
            if robot.attempt is not None:
                robot.attempt.actor.stop.remote()
                stops[robot.attempt.actor.poll.remote(robot.offsets)] = robot
        if stops:
            ready, _ = ray.wait(list(stops), num_returns=len(stops), timeout=15.0)
            for ref in ready:
                robot = stops[ref]
                try:
                    self._append_logs(robot, ray.get(ref)[1])
                    self._sync(robot, timeout=10.0)
                except (RayError, GetTimeoutError):
                    continue
        for robot in live:
            robot.history[-1]["outcome"] = "stopped"
            self._record(robot)
        self._retire(live, timeout=10.0)
        self.robots = []

    def close(self) -> None:
        ray.shutdown()


def _where(value: dict[str, Any]) -> dict[str, Any]:
    return {k: value[k] for k in ("node_id", "node_ip", "pid") if k in value}
