"""A robot's downloads reuse the buffer of a model it let go of (``fedrl.codec.BufferPool``),
never one whose arrays it still holds: real gRPC on 127.0.0.1, a model over 1 MiB."""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import pytest

from fedclient.client import GlobalModel

pytestmark = pytest.mark.asyncio


def _large(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "w": rng.standard_normal((600, 500), dtype=np.float32),  # 1.2 MB
        "b": rng.standard_normal(500, dtype=np.float32),
    }


async def test_a_download_never_writes_over_a_model_still_held_and_reuses_one_let_go(
    server_factory: Any,
) -> None:
    initial = _large(0)
    trained = {k: v + np.float32(1.0) for k, v in initial.items()}
    async with server_factory(rounds=3, min_clients=1) as srv:
        robot = srv.client("robot-a")
        await robot.join()
        await srv.publish_initial(initial)
        # Prepare: version 0 downloaded and held, version 1 made by one update (Exchange)
        v0 = await robot.pull(-1)
        assert isinstance(v0, GlobalModel) and v0.version == 0
        held = {k: v.copy() for k, v in v0.weights.items()}
        _, v1 = await robot.push_and_pull(trained, base_version=0, num_samples=1, wait=10)
        assert isinstance(v1, GlobalModel) and v1.version == 1
        # Execute: version 1 again while one array of version 0 is held, then again once
        # that download is let go of
        w0 = v0.weights["w"]
        del v0
        again = await robot.pull(-1)
        assert isinstance(again, GlobalModel)
        free = weakref.ref(again.weights["w"].base)  # (the buffer: every array refers to it)
        np.testing.assert_array_equal(w0, held["w"])  # untouched
        held_again = {k: v.copy() for k, v in again.weights.items()}
        del again
        reused = await robot.pull(-1)
        await robot.close()
    # Assert: a buffer let go of is reused; one still in use never is; every value intact
    assert isinstance(reused, GlobalModel)
    assert free() is not None and reused.weights["w"].base is free()
    np.testing.assert_array_equal(w0, held["w"])
    for a in (v1.weights["w"], reused.weights["w"]):
        assert not np.shares_memory(a, w0)
    for name, expected in trained.items():
        np.testing.assert_allclose(np.asarray(v1.weights[name], np.float32), expected, rtol=1e-6)
        np.testing.assert_array_equal(held_again[name], v1.weights[name])
        np.testing.assert_array_equal(reused.weights[name], v1.weights[name])
