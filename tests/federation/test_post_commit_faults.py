"""Failures after a version's transaction committed (``Coordinator._commit``,
``_submit_initial``): the version is durable, so the server moves to it and publishes it; what
the failed step left behind (an update's file, old model files) is logged and cleaned up by a
later version or the next start. Missed-round rows commit with their version."""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import sqlite3
import types
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
from fed_helpers import Model, make_model
from live_server import LiveServer

import fedserver.store as store_module

pytestmark = pytest.mark.asyncio

Step = Literal["prune", "remove", "sync-reset"]

_EVENT = {
    "prune": "models_not_pruned",
    "remove": "update_files_not_removed",
    "sync-reset": "post_commit_error",
}
"""What each failed step is logged as."""


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


class _Fault:
    """One failure, the first time its step runs after :attr:`armed` is set."""

    def __init__(self) -> None:
        self.armed = False
        self.fired = 0

    def take(self) -> bool:
        if not self.armed:
            return False
        self.armed = False
        self.fired += 1
        return True


def _inject(step: Step, srv: LiveServer, monkeypatch: pytest.MonkeyPatch) -> _Fault:
    """Make ``step`` of a version's commit fail once armed: the deletion of old model files
    (``prune``), the removal of a folded update's file (``remove``: EIO from the rename or
    unlink of ``updates/<id>.fedrlt``), or SQLite's ``synchronous`` reset that follows the
    version's COMMIT (``sync-reset``: stands for any error raised once the COMMIT is done)."""
    fault = _Fault()
    store = srv.store
    if step == "prune":
        real_prune = store.prune_models

        def prune(keep_from: int) -> None:
            if fault.take():
                raise OSError(errno.EIO, "Input/output error")
            real_prune(keep_from)

        monkeypatch.setattr(store, "prune_models", prune)
    elif step == "remove":
        updates = os.fspath(store.updates)

        def folded(path: Any) -> bool:
            name = os.fspath(path)
            return (
                os.path.dirname(name) == updates
                and name.endswith(".fedrlt")
                and not os.path.basename(name).startswith(".")  # (not a temporary file)
                and fault.take()
            )

        def replace(src: Any, dst: Any) -> None:
            if folded(src):
                raise OSError(errno.EIO, "Input/output error")
            os.replace(src, dst)

        def unlink(path: Any, *, dir_fd: int | None = None) -> None:
            if folded(path):
                raise OSError(errno.EIO, "Input/output error")
            os.unlink(path, dir_fd=dir_fd)

        layer = types.SimpleNamespace(
            **{name: getattr(os, name) for name in dir(os) if not name.startswith("__")}
        )
        layer.replace, layer.unlink = replace, unlink
        monkeypatch.setattr(store_module, "os", layer)
    else:
        real_synchronous = store._synchronous

        def synchronous(level: str) -> None:
            if level == "NORMAL" and fault.take():
                raise sqlite3.OperationalError("disk I/O error")
            real_synchronous(level)

        monkeypatch.setattr(store, "_synchronous", synchronous)
    return fault


def _names(folder: Path, pattern: str) -> list[str]:
    return sorted(p.name for p in folder.glob(pattern))


def _events(caplog: pytest.LogCaptureFixture) -> dict[str, int]:
    """Event name -> the highest level it was logged at."""
    seen: dict[str, int] = {}
    for r in caplog.records:
        seen[r.getMessage()] = max(seen.get(r.getMessage(), 0), r.levelno)
    return seen


@pytest.mark.parametrize("step", ["prune", "remove", "sync-reset"])
async def test_a_failure_after_a_versions_commit_still_publishes_it(
    server_factory: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    step: Step,
) -> None:
    # Prepare: one robot, synchronous rounds, 2 kept versions (version 2's commit is the
    # first to delete a model file: v0's); the step fails once, in version 2's commit
    model = make_model(11)
    caplog.set_level(logging.INFO, logger="fedserver")
    async with server_factory(rounds=3, min_clients=1, keep_versions=1, norm_bound=0) as srv:
        fault = _inject(step, srv, monkeypatch)
        await srv.publish_initial(model)
        async with srv.client("r") as robot:
            await robot.join()
            weights, got = model, []
            # Execute: three rounds; version 2's commit meets the failure
            for version in (1, 2, 3):
                fault.armed = version == 2
                await robot.push(
                    _plus(weights, 1.0),
                    base_version=version - 1,
                    num_samples=1,
                    update_id=f"r{version}",
                )
                served = await robot.wait_for_model(version - 1, timeout=10)
                got.append(served.version)
                weights = served.weights
                if version == 2:
                    after_failure = (
                        _names(srv.store.models, "v*.fedrlt"),
                        _names(srv.store.updates, "*.fedrlt"),
                    )
        models = _names(srv.store.models, "v*.fedrlt")
        updates = _names(srv.store.updates, "*.fedrlt")
    events = _events(caplog)
    # Assert: the robot got every version, its weights built on the one before; the failure
    # was logged (not retried as a failed commit); what it left behind is gone by version 3
    assert got == [1, 2, 3] and fault.fired == 1
    np.testing.assert_allclose(weights["fc1.bias"], model["fc1.bias"] + 3.0, rtol=1e-6)
    assert events.get(_EVENT[step], 0) >= logging.WARNING
    assert "commit_failed" not in events and "deadline_loop_error" not in events
    if step == "prune":
        assert "v00000000.fedrlt" in after_failure[0]
    if step == "remove":
        assert "r2.fedrlt" in after_failure[1]
    assert models == ["v00000002.fedrlt", "v00000003.fedrlt"]
    assert updates == []


@pytest.mark.parametrize("step", ["remove", "sync-reset"])
async def test_a_failure_after_the_initial_models_commit_still_publishes_it(
    server_factory: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    step: Step,
) -> None:
    model = make_model(12)
    caplog.set_level(logging.INFO, logger="fedserver")
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        fault = _inject(step, srv, monkeypatch)
        fault.armed = True
        # Execute: the initial model's commit meets the failure
        await srv.publish_initial(model)
        async with srv.client("r") as robot:
            await robot.join()
            v0 = await robot.wait_for_model(-1, timeout=10)
            await robot.push(_plus(v0.weights, 1.0), base_version=0, num_samples=1)
            v1 = await robot.wait_for_model(0, timeout=10)
        updates = _names(srv.store.updates, "*.fedrlt")
    # Assert: version 0 was published (and the run goes on), the failure logged
    assert fault.fired == 1 and v0.version == 0 and v1.version == 1
    np.testing.assert_array_equal(v0.weights["fc2.weight"], model["fc2.weight"])
    assert _events(caplog).get(_EVENT[step], 0) >= logging.WARNING
    assert updates == []


async def test_an_initial_model_whose_commit_failed_counts_when_sent_again(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: version 0's commit fails once, before its transaction (a full disk)
    model = make_model(13)
    async with server_factory(rounds=1, min_clients=1) as srv:
        real_commit = srv.store.commit_version
        failures = 1

        def commit(*args: Any, **kwargs: Any) -> None:
            nonlocal failures
            if failures:
                failures -= 1
                raise OSError(errno.ENOSPC, "No space left on device")
            real_commit(*args, **kwargs)

        monkeypatch.setattr(srv.store, "commit_version", commit)
        # Execute: the operator's upload is told UNAVAILABLE and retried by the library
        async with srv.operator() as op:
            result = await op.push(model, base_version=-1, num_samples=0, initial=True)
        async with srv.client("r") as robot:
            v0 = await robot.wait_for_model(-1, timeout=10)
    # Assert: the retry was taken as the initial model, not answered as a duplicate of the
    # upload whose version was never committed
    assert failures == 0 and not result.duplicate
    assert v0.version == 0
    np.testing.assert_array_equal(v0.weights["fc1.weight"], model["fc1.weight"])


async def test_missed_rounds_commit_with_their_version(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: robots a and b; the round closes at its deadline with a's update only, while
    # the state database refuses rows of missed rounds (a trigger raising SQLite's error)
    model = make_model(14)
    caplog.set_level(logging.INFO, logger="fedserver")
    async with server_factory(rounds=2, min_clients=1, round_deadline=0.5, norm_bound=0) as srv:
        await srv.publish_initial(model)
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        db = srv.store._db
        async with srv.coordinator._lock:  # (no transaction of the server's is open)
            db.execute(
                "CREATE TEMP TRIGGER refuse_missed BEFORE INSERT ON missed "
                "BEGIN SELECT RAISE(ABORT, 'disk I/O error'); END"
            )
        await a.push(_plus(model, 1.0), base_version=0, num_samples=1)
        # Execute: the round's commit fails on b's missed-round row, then the disk recovers
        for _ in range(100):
            if any(r.getMessage() == "commit_failed" for r in caplog.records):
                break
            await asyncio.sleep(0.05)
        async with srv.coordinator._lock:
            during = srv.store.latest_version()
            db.execute("DROP TRIGGER refuse_missed")
        v1 = await a.wait_for_model(0, timeout=10)
        status = await b.status()
        rows = db.execute("SELECT client_id, round FROM missed").fetchall()
        for c in (a, b):
            await c.close()
    # Assert: the version did not commit without its missed rows; its retry committed both
    assert during == 0
    assert v1.version == 1
    assert rows == [("b", 1)] and status.missed_rounds == [1]


async def test_model_files_a_failed_prune_left_are_deleted_at_the_next_start(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a run whose last version's prune fails (v0 stays beside v1 and v2)
    model = make_model(15)
    config = {"rounds": 2, "min_clients": 1, "keep_versions": 1, "norm_bound": 0}
    async with server_factory(**config) as srv:
        fault = _inject("prune", srv, monkeypatch)
        await srv.publish_initial(model)
        async with srv.client("r") as robot:
            await robot.join()
            weights = model
            for version in (1, 2):
                fault.armed = version == 2
                await robot.push(_plus(weights, 1.0), base_version=version - 1, num_samples=1)
                weights = (await robot.wait_for_model(version - 1, timeout=10)).weights
        left = _names(srv.store.models, "v*.fedrlt")
    monkeypatch.undo()
    # Execute: the server starts again on the state directory
    async with server_factory(**config) as srv:
        status = srv.coordinator.status()
        models = _names(srv.store.models, "v*.fedrlt")
    # Assert: the start deleted what the prune left; the kept versions are untouched
    assert fault.fired == 1 and "v00000000.fedrlt" in left
    assert status.global_version == 2 and status.state == "complete"
    assert models == ["v00000001.fedrlt", "v00000002.fedrlt"]
