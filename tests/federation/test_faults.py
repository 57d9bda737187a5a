"""Durability under faults: I/O errors and a full disk during commits and uploads, damaged
state files at start, two servers on one state directory or port."""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sec_helpers import call, upload_messages

from fedclient.client import ClientCredentials, FederationClient, RetryPolicy
from fedserver.store import (
    CorruptFileError,
    StateDirLockedError,
    StateStore,
    read_tensors,
    write_tensors_atomic,
)


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


def _flip_bit(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset % len(data)] ^= 1 << (offset % 8)
    path.write_bytes(bytes(data))


# -- I/O errors while committing ------------------------------------------------------------
async def test_io_error_during_a_commit_keeps_the_batch_and_the_deadline_task(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a 2-robot round whose version commit fails with EIO until the disk recovers
    model = make_model(0)
    async with server_factory(rounds=2, min_clients=2, round_deadline=1.0) as srv:
        await srv.publish_initial(model)
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        broken = True
        real_commit = srv.store.commit_version

        def commit(*args: Any, **kwargs: Any) -> None:
            if broken:
                raise OSError(errno.EIO, "Input/output error")
            real_commit(*args, **kwargs)

        monkeypatch.setattr(srv.store, "commit_version", commit)
        # Execute: both report; the aggregation's commit fails
        await a.push(_plus(model, 1.0), base_version=0, num_samples=1, update_id="a1")
        await b.push(_plus(model, 3.0), base_version=0, num_samples=1, update_id="b1")
        await asyncio.sleep(1.5)  # past the deadline: the deadline task retries (and fails)
        during = srv.coordinator.status()
        in_db = sorted(r.update_id for r in srv.store.pending_updates())
        timer = srv.coordinator._timer
        timer_alive = timer is not None and not timer.done()
        retry = await a.push(_plus(model, 1.0), base_version=0, num_samples=1, update_id="a1")
        broken = False
        recovered = time.monotonic()
        v1 = await a.wait_for_model(0, timeout=10)
        elapsed = time.monotonic() - recovered
        rows = srv.store._db.execute(
            "SELECT update_id, applied_version FROM updates ORDER BY update_id"
        ).fetchall()
        for c in (a, b):
            await c.close()
    # Assert: memory and database agree (both updates pending, no version), the deadline task
    # lived on, the round closed within a second of the disk's recovery, each update once
    assert during.global_version == 0 and during.pending_updates == 2
    assert in_db == ["a1", "b1"]
    assert timer_alive
    assert retry.duplicate
    assert elapsed < 1.0 + 0.5 and v1.version == 1
    assert [r for r in rows if r[0] in ("a1", "b1")] == [("a1", 1), ("b1", 1)]
    np.testing.assert_allclose(v1.weights["fc1.bias"], model["fc1.bias"] + 2.0, rtol=1e-6)


async def test_disk_full_during_an_upload_is_unavailable_then_retried(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fedserver import store as store_module

    model = make_model(1)
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        robot = srv.client("r")
        await robot.join()
        failures = 3
        real_write = store_module.TensorFileWriter.write

        def write(self: Any, data: Any) -> None:
            nonlocal failures
            if failures > 0 and "updates" in str(self.path):
                failures -= 1
                raise OSError(errno.ENOSPC, "No space left on device")
            real_write(self, data)

        monkeypatch.setattr(store_module.TensorFileWriter, "write", write)
        # a raw call sees UNAVAILABLE and leaves nothing behind...
        async with srv.channel() as channel:
            code = await call(
                channel, "UploadUpdate", upload_messages(model, client_id="r"), srv.metadata("r")
            )
        leftovers = list(srv.store.updates.iterdir())
        # ...and the library retries until the disk takes the update
        result = await robot.push(_plus(model, 1.0), base_version=0, num_samples=1)
        v1 = await robot.wait_for_model(0, timeout=10)
        await robot.close()
    assert code == grpc.StatusCode.UNAVAILABLE and leftovers == []
    assert result.message == "accepted" and failures == 0
    np.testing.assert_allclose(v1.weights["fc2.weight"], model["fc2.weight"] + 1.0, rtol=1e-6)


def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"],
        capture_output=True,
        timeout=10,
    )
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs a private mount namespace (tmpfs)")
async def test_a_really_full_disk_stalls_nothing(server_process: Any, tmp_path: Path) -> None:
    # Prepare: a server whose state directory is a 4 MiB tmpfs of its own (a private mount
    # namespace), reached from here through /proc/PID/root
    mount = tmp_path / "small"
    mount.mkdir()
    init = tmp_path / "init.npz"
    model = {"w": np.zeros(16 << 10, np.float32)}  # 64 KiB
    np.savez(init, **model)  # type: ignore[arg-type]
    proc = server_process(
        ["--listen", "127.0.0.1:0", "--state-dir", str(mount / "state"), "--rounds", "2",
         "--min-clients", "2", "--initial-model", str(init)]
    )  # fmt: skip
    # the robots' tokens are issued inside the namespace, where the state directory is
    tokens = tmp_path / "tokens"
    tokens.mkdir()
    add = " && ".join(
        f"{sys.executable} -m fedserver.cli robots add {r} --state-dir {mount / 'state'} "
        f"--token-file {tokens / r}"
        for r in ("a", "b")
    )
    proc.wrap = [
        "unshare", "-m", "sh", "-c",
        f'mount -t tmpfs -o size=4m tmpfs {mount} && {add} && exec "$@"', "-",
    ]  # fmt: skip
    proc.start(timeout=60)
    assert proc.proc is not None
    inside = Path(f"/proc/{proc.proc.pid}/root") / str(mount).lstrip("/")
    patient = RetryPolicy(initial=0.05, max_delay=0.3, max_elapsed=30)
    a, b = (
        FederationClient(
            proc.target,
            r,
            retry=patient,
            call_timeout=10,
            credentials=ClientCredentials(token=(tokens / r).read_text().strip()),
        )
        for r in ("a", "b")
    )
    await a.join()
    await b.join()
    filler = inside / "filler"
    with open(filler, "wb") as fh:  # fill the disk
        try:
            while True:
                fh.write(b"\0" * (256 << 10))
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    # Execute: both robots push into a full disk (they are told UNAVAILABLE and retry)...
    pushes = asyncio.gather(
        a.push(_plus(model, 1.0), base_version=0, num_samples=1),
        b.push(_plus(model, 3.0), base_version=0, num_samples=1),
    )
    await asyncio.sleep(1.5)
    stalled = await a.status()
    filler.unlink()  # ...until space returns
    results = await asyncio.wait_for(pushes, 30)
    v1 = await a.wait_for_model(0, timeout=10)
    for c in (a, b):
        await c.close()
    log = proc.log.read_text()
    assert proc.terminate() == 0
    # Assert: nothing was accepted while full, everything once space returned, each once
    assert stalled.pending_updates == 0 and stalled.global_version == 0
    assert "No space left on device" in log
    assert [r.message for r in results] == ["accepted", "accepted"]
    np.testing.assert_allclose(np.asarray(v1.weights["w"], np.float32), 2.0, rtol=1e-6)


# -- damaged state files --------------------------------------------------------------------
async def _two_versions(server_factory: Any, strategy: str = "fedavg") -> Model:
    """Run a server to version 1 (v0 = make_model(2), v1 = v0 + 1); returns v0."""
    model = make_model(2)
    async with server_factory(rounds=3, strategy=strategy) as srv:
        await srv.publish_initial(model)
        async with srv.client("a") as a:
            await a.join()
            await a.push(_plus(model, 1.0), base_version=0, num_samples=1)
            await a.wait_for_model(0, timeout=10)
    return model


@pytest.mark.parametrize("damage", ["bit-flip", "truncation", "header-flip", "state-file"])
async def test_a_damaged_newest_model_falls_back_to_the_previous_version(
    server_factory: Any, tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture
) -> None:
    strategy = "fedavgm" if damage == "state-file" else "fedavg"  # fedavgm: server momentum
    model = await _two_versions(server_factory, strategy)
    v1 = tmp_path / "state" / "models" / "v00000001.fedrlt"
    if damage == "bit-flip":
        _flip_bit(v1, v1.stat().st_size - 100)  # in the data
    elif damage == "truncation":
        os.truncate(v1, v1.stat().st_size - 7)
    elif damage == "header-flip":
        _flip_bit(v1, 30)  # in the JSON header
    else:  # the model is fine, its optimiser state is not: the version is unusable
        state = tmp_path / "state" / "models" / "v00000001.opt.fedrlt"
        _flip_bit(state, state.stat().st_size - 3)
    with caplog.at_level(logging.WARNING, logger="fedserver"):
        async with server_factory(rounds=3, strategy=strategy) as srv:
            status = srv.coordinator.status()
            async with srv.client("a") as a:
                served = await a.pull(1)  # a robot that held version 1
    events = [r.getMessage() for r in caplog.records]
    assert "model_corrupt" in events and "model_recovered" in events
    assert status.global_version == 2  # v0's weights, published again as a new version
    assert served is not None and served.version == 2
    for name, array in model.items():
        np.testing.assert_array_equal(served.weights[name], array)
    assert any((tmp_path / "state" / "corrupt").iterdir())  # kept for inspection


@pytest.mark.parametrize("damage", ["bit-flip", "12-bytes", "empty"])
async def test_a_damaged_update_is_lost_and_the_server_starts(
    server_factory: Any, tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture
) -> None:
    model = make_model(3)
    async with server_factory(rounds=2, min_clients=2) as srv:
        await srv.publish_initial(model)
        async with srv.client("a") as a:
            await a.join()
            await a.push(_plus(model, 1.0), base_version=0, num_samples=1, update_id="hurt")
    path = tmp_path / "state" / "updates" / "hurt.fedrlt"
    if damage == "bit-flip":
        _flip_bit(path, path.stat().st_size - 5)
    else:
        path.write_bytes(path.read_bytes()[: 12 if damage == "12-bytes" else 0])
    with caplog.at_level(logging.WARNING, logger="fedserver"):
        async with server_factory(rounds=2, min_clients=2) as srv:
            status = srv.coordinator.status()
            async with srv.client("a") as a:
                again = await a.push(
                    _plus(model, 1.0), base_version=0, num_samples=1, update_id="hurt"
                )
    assert "update_lost" in [r.getMessage() for r in caplog.records]
    assert status.pending_updates == 0 and status.global_version == 0
    assert not again.duplicate  # sent again, it counts


async def test_no_readable_version_is_a_clear_error(server_factory: Any, tmp_path: Path) -> None:
    await _two_versions(server_factory)
    for path in (tmp_path / "state" / "models").glob("v*.fedrlt"):
        _flip_bit(path, path.stat().st_size - 1)
    with pytest.raises(RuntimeError, match="no kept model version reads back intact"):
        async with server_factory(rounds=3):
            pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(position=st.integers(min_value=0), drop=st.integers(min_value=0, max_value=2000))
def test_a_damaged_tensor_file_is_never_read_as_data(
    tmp_path_factory: pytest.TempPathFactory, position: int, drop: int
) -> None:
    path = tmp_path_factory.mktemp("t") / "m.fedrlt"
    arrays: dict[str, np.ndarray] = {"a": np.arange(300, dtype=np.float32), "b": np.ones((4, 5))}
    write_tensors_atomic(path, arrays, sync=False)
    size = path.stat().st_size
    if drop:
        os.truncate(path, max(size - drop, 0))
    else:
        _flip_bit(path, position % size)
        position = position % size
    with pytest.raises((CorruptFileError, FileNotFoundError)):
        read_tensors(path)


# -- one state directory, one port ----------------------------------------------------------
async def test_a_second_server_on_the_same_state_dir_refuses_to_start(
    server_factory: Any, tmp_path: Path, server_process: Any
) -> None:
    model = make_model(4)
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        with pytest.raises(
            StateDirLockedError, match=f"in use by another fedserver .pid {os.getpid()}"
        ):
            StateStore(tmp_path / "state")
        second = subprocess.run(
            [sys.executable, "-m", "fedserver.cli", "--listen", "127.0.0.1:0", "--state-dir",
             str(tmp_path / "state")],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        # the first server is unharmed: its upload commits
        async with srv.client("a") as a:
            await a.join()
            await a.push(_plus(model, 1.0), base_version=0, num_samples=1)
            v1 = await a.wait_for_model(0, timeout=10)
    assert second.returncode == 1 and "in use by another fedserver" in second.stderr
    assert v1.version == 1


def test_a_second_server_on_the_same_port_fails_to_bind(
    server_process: Any, tmp_path: Path
) -> None:
    first = server_process(["--listen", "127.0.0.1:0", "--state-dir", str(tmp_path / "one")])
    first.start()
    second = subprocess.run(
        [sys.executable, "-m", "fedserver.cli", "--listen", f"127.0.0.1:{first.port}",
         "--state-dir", str(tmp_path / "two")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert first.terminate() == 0
    assert second.returncode == 1 and "address in use" in second.stderr
