"""Keepalive pings over real gRPC on 127.0.0.1: a robot's pings at the rate the server allows
never cost it a call, and a peer that pings faster than ``[limits] min_ping_interval`` is sent
away (gRPC's GOAWAY "too_many_pings")."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from fed_helpers import make_model

from fedclient.client import RetryPolicy
from fedclient.transport import TransportError
from fedserver.config import Limits

pytestmark = pytest.mark.asyncio

NO_RETRY = RetryPolicy(initial=0.05, max_delay=0.1, max_elapsed=0.5)
"""A failed call fails the test instead of being retried on a new connection."""


async def test_pings_at_the_allowed_rate_never_cost_a_robot_its_long_poll(
    server_factory: Any,
) -> None:
    # Prepare: pings allowed every 0.5 s; the robot pings every 1 s of a 10 s long-poll,
    # during which the server sends it nothing after answering one status call
    limits = Limits(keepalive_time=60.0, min_ping_interval=0.5)
    async with server_factory(rounds=2, min_clients=1, limits=limits) as srv:
        await srv.publish_initial(make_model(0))
        async with srv.client("r", keepalive=1.0, retry=NO_RETRY) as robot:
            await robot.join()

            async def ask_status() -> None:
                await asyncio.sleep(0.3)
                await robot.status()

            # Execute
            asked = asyncio.create_task(ask_status())
            answer = await robot.pull(0, wait=10.0)
            await asked
    # Assert: the long-poll ran its course (no newer version): about ten pings, no strike
    assert answer is None


async def test_a_peer_that_pings_too_often_is_sent_away(server_factory: Any) -> None:
    # Prepare: pings allowed every 5 s; this client pings every 0.2 s
    limits = Limits(keepalive_time=60.0, min_ping_interval=5.0)
    async with server_factory(rounds=2, min_clients=1, limits=limits) as srv:
        await srv.publish_initial(make_model(0))
        async with srv.client("r", keepalive=0.2, retry=NO_RETRY) as robot:
            await robot.join()
            # Execute / Assert: the server ends the connection, and the call with it
            with pytest.raises(TransportError, match="Too many pings"):
                await robot.pull(0, wait=10.0)
