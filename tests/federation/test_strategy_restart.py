"""Restarting a state directory with another strategy: refused by name, never "corrupt".

A version's strategy state (``vN.opt.fedrlt``) records which strategy wrote it. A restart whose
strategy keeps other state (fedadam then fedavg; adam then yogi, whose keys are the same) must
stop with a message naming the version and both strategies, move nothing to ``corrupt/``, and
with ``reset_strategy_state`` go on from that version's weights with fresh state.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model
from live_server import LiveServer

from fedserver.config import ServerConfig
from fedserver.coordinator import StrategyStateMismatchError
from fedserver.store import _WRITTEN_BY, read_tensors, write_tensors_atomic

pytestmark = pytest.mark.asyncio


def _trained(model: Model, seed: int) -> Model:
    rng = np.random.default_rng(seed)
    return {
        k: v + (rng.standard_normal(v.shape) * 0.1).astype(np.float32) for k, v in model.items()
    }


async def _rounds(server_factory: Any, strategy: str, rounds: int, **extra: Any) -> Model:
    """Run ``rounds`` synchronous rounds of 2 robots (from a fresh model, or from where the
    state directory is); returns the last published weights."""
    async with server_factory(rounds=4, min_clients=2, strategy=strategy, **extra) as srv:
        if srv.coordinator.version < 0:
            await srv.publish_initial(make_model(1))
        async with srv.client("a") as a, srv.client("b") as b:
            await a.join()
            await b.join()
            for _ in range(rounds):
                version: int = srv.coordinator.version
                model: Model = (await a.pull(-1)).weights
                await a.push(_trained(model, 2 * version), base_version=version, num_samples=1)
                await b.push(_trained(model, 2 * version + 1), base_version=version, num_samples=1)
                await a.wait_for_model(version, timeout=10)
            latest = await a.pull(-1)
    assert latest is not None
    weights: Model = latest.weights
    return weights


def _files(state: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((state / "models").iterdir())}


async def _refused(state: Path, strategy: str) -> str:
    """Start a server on ``state`` with ``strategy``; it must refuse. Returns the message."""
    srv = LiveServer(ServerConfig(state_dir=state, listen="127.0.0.1:0", strategy=strategy))
    try:
        with pytest.raises(StrategyStateMismatchError) as refusal:
            await srv.coordinator.start()
    finally:
        srv.store.close()
    return str(refusal.value)


async def test_fedadam_then_fedavg_is_refused_and_nothing_moves(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare: two fedadam rounds (versions 1 and 2 carry Adam's m and v)
    state = tmp_path / "state"
    await _rounds(server_factory, "fedadam", 2)
    before = _files(state)

    # Execute
    message = await _refused(state, "fedavg")

    # Assert: the message says which version, who wrote it, who is configured, what to do
    assert "version 2" in message
    assert "'fedadam'" in message and "server_opt=adam" in message
    assert "'fedavg'" in message and "server_opt=sgd" in message
    assert "--reset-strategy-state" in message
    assert not (state / "corrupt").exists()
    assert _files(state) == before  # no version quarantined, none republished


async def test_reset_strategy_state_continues_from_the_newest_weights(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare
    state = tmp_path / "state"
    v2 = await _rounds(server_factory, "fedadam", 2)

    # Execute: fedavg with the reset option serves version 2, then runs a round from it
    async with server_factory(strategy="fedavg", reset_strategy_state=True) as srv:
        version = srv.coordinator.version
        async with srv.client("c") as c:
            served = await c.pull(-1)
    v3 = await _rounds(server_factory, "fedavg", 1, reset_strategy_state=True)

    # Assert: the same weights as version 2; the next version is plain FedAvg from them, and
    # once it is published the option is no longer needed
    assert version == 2 and served is not None and served.version == 2
    for name, array in v2.items():
        np.testing.assert_array_equal(served.weights[name], array)
    for name, array in v2.items():
        mean = (_trained(v2, 4)[name] - array + _trained(v2, 5)[name] - array) / 2
        np.testing.assert_allclose(v3[name], array + mean, rtol=1e-6, atol=1e-6)
    async with server_factory(strategy="fedavg") as srv:
        assert srv.coordinator.version == 3
    assert not (state / "corrupt").exists()


async def test_adam_then_yogi_is_refused_though_their_keys_match(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare
    await _rounds(server_factory, "fedadam", 1)

    # Execute
    message = await _refused(tmp_path / "state", "fedyogi")

    # Assert
    assert "version 1" in message and "server_opt=yogi" in message
    assert not (tmp_path / "state" / "corrupt").exists()


async def test_state_without_a_record_still_loads_and_a_mismatch_is_still_refused(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare: version 1's state file as a server before the record wrote it
    state = tmp_path / "state"
    await _rounds(server_factory, "fedavgm", 1)
    path = state / "models" / "v00000001.opt.fedrlt"
    arrays = read_tensors(path)
    del arrays[_WRITTEN_BY]
    write_tensors_atomic(path, arrays)

    # Execute
    async with server_factory(strategy="fedavgm") as srv:
        loaded = srv.coordinator.strategy.state_dict()
    message = await _refused(state, "fedadam")

    # Assert: the same strategy takes the old state; another one is refused by its keys
    assert sorted(loaded) == sorted(arrays)
    assert "version 1" in message and "did not record" in message and "m.0" in message
    assert not (state / "corrupt").exists()


async def test_the_cli_refuses_with_exit_1_and_takes_the_flag(
    server_factory: Any, tmp_path: Path
) -> None:
    # Prepare
    state = tmp_path / "state"
    await _rounds(server_factory, "fedadam", 1)
    args = [sys.executable, "-m", "fedserver.cli", "--listen", "127.0.0.1:0"]
    args += ["--state-dir", str(state), "--strategy", "fedavg"]
    port_file = tmp_path / "port"

    # Execute
    refused = subprocess.run(args, capture_output=True, text=True, timeout=60)
    reset = subprocess.Popen(
        [*args, "--reset-strategy-state", "--port-file", str(port_file)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(600):
            if port_file.exists() or reset.poll() is not None:
                break
            await asyncio.sleep(0.05)
        served = port_file.exists()
    finally:
        reset.terminate()
        _, log = reset.communicate(timeout=30)

    # Assert: the refusal is one error line, not a traceback; with the flag the server serves
    assert refused.returncode == 1, refused.stderr
    assert "fedserver: error:" in refused.stderr and "Traceback" not in refused.stderr
    assert "--reset-strategy-state" in refused.stderr
    assert served, log
    assert "strategy_state_reset" in log
