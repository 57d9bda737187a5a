"""The federated loop uploads each round's update and receives the next version in one call
(ExchangeSmall for a small model, else Exchange) where the server has it, and in two calls
where it does not."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from live_server import CountingInterceptor, second_face

from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun


@pytest.mark.asyncio
@pytest.mark.parametrize("missing", [(), ("ExchangeSmall",), ("ExchangeSmall", "Exchange")])
async def test_each_round_is_one_call_where_the_server_has_exchange(
    tmp_path: Path, server_factory: Any, missing: tuple[str, ...]
) -> None:
    async with server_factory(rounds=2, min_clients=1) as srv:
        counting = CountingInterceptor(without=missing)
        async with second_face(srv, counting) as target:
            final = await _run(tmp_path, srv, target)
        rows = srv.store._db.execute(
            "SELECT base_version, applied_version FROM updates WHERE base_version >= 0"
        ).fetchall()
        v2 = srv.store.load_model(2)
    assert sorted(rows) == [(0, 1), (1, 2)]
    for name, array in v2.items():
        np.testing.assert_array_equal(final[name], array)
    calls, order = counting.calls, counting.order
    if not missing:
        # both updates (the paper's network: 133 kB) went up in ExchangeSmall calls, which
        # brought back versions 1 and 2 (each call may wait status_poll for them: ample
        # here): the only download is version 0's
        assert calls["ExchangeSmall"] == 2 and calls["UploadUpdate"] == calls["Exchange"] == 0
        assert calls["DownloadModel"] == 1, calls
    elif missing == ("ExchangeSmall",):
        # asked once, then streamed: one Exchange per round
        assert calls["ExchangeSmall"] == 1 and order.index("ExchangeSmall") < order.index(
            "Exchange"
        )
        assert calls["Exchange"] == 2 and calls["UploadUpdate"] == 0, calls
        assert calls["DownloadModel"] == 1, calls
    else:
        # tried until the server said it has no such method, then never again (a first try
        # of Exchange may end INTERNAL instead: grpc.aio reports a write that loses the race
        # with the server's status so, grpc/grpc#36066; that try is retried)
        first_upload = order.index("UploadUpdate")
        assert calls["ExchangeSmall"] == 1 and calls["Exchange"] >= 1
        assert not {"Exchange", "ExchangeSmall"} & set(order[first_upload:]), calls
        assert calls["UploadUpdate"] >= 2 and calls["DownloadModel"] >= 3, calls


async def _run(tmp_path: Path, srv: Any, target: str) -> Any:
    cfg = parse_robot_config(
        {
            "robot": {"id": "r", "seed": 1, "out": str(tmp_path / "r")},
            "server": {
                "address": target,
                "token_file": str(srv.token_file("r")),
                "status_poll": 5.0,  # (how long an Exchange may wait for the next version)
                "retry_max_elapsed": 10.0,
            },
            "train": {"episodes_per_round": 2, "eval_episodes": 1, "max_episode_steps": 30},
            "learner": {"burn_in": 32},
        }
    )
    env: Any = make_env(cfg)
    try:
        run = FederatedRun(cfg, tmp_path / "r", env)
        await srv.publish_initial(run.learner.get_weights())
        return await asyncio.wait_for(run.run(), 120)
    finally:
        env.close()
