"""``fedserver --tensorboard DIR``: per-round scalars from a real server process."""

from __future__ import annotations

import asyncio
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import ServerProcess, make_model
from tb_helpers import scalars

from fedclient.client import InvalidRequestError
from fedserver.logfmt import log_event
from fedserver.tracking import attach


def _norm(delta: dict[str, np.ndarray]) -> float:
    return math.sqrt(sum(float(np.sum(d.astype(np.float64) ** 2)) for d in delta.values()))


@pytest.mark.asyncio
async def test_each_round_writes_participants_norms_rejections_and_client_metrics(
    tmp_path: Path,
) -> None:
    # Prepare: a 2-round, 2-robot server writing TensorBoard scalars (the norm bound off: the
    # deltas are exactly the shifts), the operator's initial model
    board = tmp_path / "tb"
    server = ServerProcess(
        ["--listen", "127.0.0.1:0", "--rounds", "2", "--min-clients", "2", "--norm-bound", "0",
         "--state-dir", str(tmp_path / "state"), "--exit-when-done", "--tensorboard", str(board)],
        tmp_path,
    )  # fmt: skip
    await asyncio.to_thread(server.start)
    a, b = (server.client(n) for n in "ab")
    shifts = {1: (1.0, 3.0), 2: (0.5, 0.5)}
    try:
        await a.join()
        await b.join()
        base = make_model(0)
        await server.publish_initial(base)
        # Execute: round 1 with one refused upload (wrong shape), then round 2
        bad = {**base, "fc1.bias": np.zeros(3, dtype=np.float32)}
        with pytest.raises(InvalidRequestError):
            await a.push(bad, base_version=0, num_samples=1)
        for version, (sa, sb) in shifts.items():
            for client, shift, reported in ((a, sa, 1.0), (b, sb, 3.0)):
                await client.push(
                    {k: v + np.float32(shift) for k, v in base.items()},
                    base_version=version - 1,
                    num_samples=5,
                    metrics={"mean_return": reported},
                )
            model = await a.wait_for_model(version - 1, timeout=30)
            base = dict(model.weights)
        await a.leave("done")
        await b.leave("done")
    finally:
        await a.close()
        await b.close()
        assert server.proc is not None
        code = server.proc.wait(timeout=30)
        server.kill()
    assert code == 0, server.log.read_text()[-2000:]
    # Assert: one point per published version with the round's figures
    got = scalars(board)
    assert got["round/participants"] == [(1, 2.0), (2, 2.0)]
    assert got["round/rejected_updates"] == [(1, 1.0), (2, 0.0)]
    assert got["round/staleness_max"] == [(1, 0.0), (2, 0.0)]
    assert got["round/failed_aggregations"] == [(1, 0.0), (2, 0.0)]
    assert all(v > 0 for _, v in got["round/aggregation_seconds"])
    size = sum(v.size for v in make_model(0).values())
    for version, (sa, sb) in shifts.items():
        norms = [_norm({"x": np.full(size, s)}) for s in (sa, sb)]
        assert got["round/update_norm_max"][version - 1][1] == pytest.approx(max(norms), rel=1e-4)
        assert got["round/update_norm_mean"][version - 1][1] == pytest.approx(
            np.mean(norms), rel=1e-4
        )
    assert got["clients/mean_return"] == [(1, 2.0), (2, 2.0)]


def test_failed_aggregations_and_refusals_are_counted_until_the_next_round(
    tmp_path: Path,
) -> None:
    # Prepare: the handler on a logger of its own, fed the coordinator's events
    logger = logging.getLogger(f"fedserver.test.{tmp_path.name}")
    logger.setLevel(logging.INFO)
    handler = attach(tmp_path / "tb", logger)
    try:
        log_event(logger, "request_rejected", error="StaleUpdateError", code="FAILED_PRECONDITION")
        log_event(logger, "request_rejected", error="UnauthenticatedError", code="UNAUTHENTICATED")
        log_event(logger, "aggregation_failed", round=1, updates=2, reason="NaN")
        log_event(logger, "aggregation_failed", round=1, updates=3, reason="NaN")
        log_event(logger, "aggregated", version=1, updates=3, missed="c", seconds=0.5)
        log_event(logger, "aggregated", version=2, updates=2, missed="-", seconds=0.25)
    finally:
        logger.removeHandler(handler)
        handler.close()
    got = scalars(tmp_path / "tb")
    assert got["round/failed_aggregations"] == [(1, 2.0), (2, 0.0)]
    assert got["round/rejected_updates"] == [(1, 1.0), (2, 0.0)]  # a bad token is no update
    assert got["round/rejected_requests"] == [(1, 2.0), (2, 0.0)]
    assert got["round/missed_clients"] == [(1, 1.0), (2, 0.0)]


def test_a_run_writes_at_most_64_robot_metric_names(tmp_path: Path) -> None:
    # Prepare: robots name their metrics; a robot sending new names every round would add
    # a TensorBoard series for each
    logger = logging.getLogger(f"fedserver.test.{tmp_path.name}")
    logger.setLevel(logging.INFO)
    handler = attach(tmp_path / "tb", logger)
    try:
        # Execute: 3 rounds of 40 new names each
        for version in (1, 2, 3):
            names: dict[str, Any] = {f"m_r{version}_{i}": 1.0 for i in range(40)}
            log_event(logger, "update_accepted", client="a", **names)
            log_event(logger, "aggregated", version=version, updates=1, missed="-", seconds=0.1)
    finally:
        logger.removeHandler(handler)
        handler.close()
    # Assert: the first 64 names are written (in every round they come), no more
    tags = [t for t in scalars(tmp_path / "tb") if t.startswith("clients/")]
    assert len(tags) == 64
    assert {f"clients/r1_{i}" for i in range(40)} <= set(tags)
