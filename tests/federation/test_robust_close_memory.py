"""A robust rule's round closes within the memory budget: the spilled updates are mapped from
their files and their deltas computed a block at a time (fedserver.strategies.lazy)."""

from __future__ import annotations

import tracemalloc
from typing import Any

import numpy as np
import pytest

from fedserver.config import Limits

ROBOTS = 10
MODEL = {"w": np.zeros((1000, 1000), np.float32), "b": np.zeros(1000, np.float32)}
MODEL_BYTES = sum(a.nbytes for a in MODEL.values())


@pytest.mark.parametrize("aggregator", ["median", "krum"])
async def test_a_robust_round_of_spilled_updates_closes_in_a_few_models_of_memory(
    server_factory: Any, aggregator: str
) -> None:
    # Prepare: a 4 MB model, room for no update in memory (every update waits on disk), ten
    # robots: robot i adds i + 1 to every weight, robot 9 adds 1,000 (bounded by the norm
    # bound, and an outlier for either rule)
    limits = Limits(pending_memory_mb=0.01)
    params = {"aggregator": aggregator, **({"f": "2"} if aggregator == "krum" else {})}
    async with server_factory(
        rounds=1, min_clients=ROBOTS, limits=limits, strategy_params=params
    ) as srv:
        await srv.publish_initial(MODEL)
        robots = [srv.client(f"r{i}") for i in range(ROBOTS)]
        for r in robots:
            await r.join()
        adds = [float(i + 1) for i in range(ROBOTS - 1)] + [1000.0]
        for r, add in zip(robots[:-1], adds[:-1], strict=True):
            await r.push(_plus(add), base_version=0, num_samples=1)
        held = [p.weights is not None for p in srv.coordinator._pending]
        last = _plus(adds[-1])

        # Execute: the last upload closes the round; what Python allocates meanwhile (numpy
        # buffers included; a mapped file's pages are not allocations)
        tracemalloc.start()
        try:
            await robots[-1].push(last, base_version=0, num_samples=1)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        v1 = await robots[0].wait_for_model(0, timeout=10)
        for r in robots:
            await r.close()

    # Assert: no update was held in memory; the close took a few models' worth (the upload,
    # the aggregate, the new model), not the ten updates read back and their ten deltas
    # (2 x 10 x 4 MB); and the rule's result, exactly: the median of 1..9 and the bounded
    # outlier is 5.5; Krum scores robots 5 and 6 alike (their six nearest are as near) and
    # takes 6, the nearer to all others, the outlier included
    assert held == [False] * (ROBOTS - 1)
    assert peak < 6 * MODEL_BYTES, f"{peak / MODEL_BYTES:.1f} models"
    expected = 5.5 if aggregator == "median" else 6.0
    np.testing.assert_array_equal(v1.weights["w"], np.full((1000, 1000), expected, np.float32))
    np.testing.assert_array_equal(v1.weights["b"], np.full(1000, expected, np.float32))


def _plus(amount: float) -> dict[str, np.ndarray]:
    return {k: v + np.float32(amount) for k, v in MODEL.items()}
