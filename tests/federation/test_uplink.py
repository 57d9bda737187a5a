"""The links to a server, a site's (``fedserver.uplink``) and a robot's (``fedclient``), over
real gRPC on 127.0.0.1 through ``FaultProxy``: how soon they are back after an outage, and
transfers over a link slower than ``call_timeout`` allows for a whole model.

The outage tests count gRPC's own connection attempts at the proxy (each one is a connection
the proxy accepts and resets, the server behind it being down). gRPC waits 1 s after the
first failed attempt, then 1.6 times longer after each (jitter 20%, up to 120 s), so after
six failures its next attempt is at least 8.4 s away: the server comes back right after the
sixth, and a link still on gRPC's defaults needs that long, one whose backoff is tied to its
retry delay (0.5 s here) about a second.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from faultproxy import FaultProxy
from fed_helpers import LiveServer, make_model

from fedclient.client import FederationClient, RetryPolicy
from fedserver.config import ServerConfig, UpstreamConfig

WEIGHTED: dict[str, Any] = {"strategy": "fedavg", "strategy_params": {"weighted": True}}
FAILED_ATTEMPTS = 6
"""gRPC connection attempts the outage lasts (its default backoff is then >= 8.4 s)."""
BACK_WITHIN = 4.0
"""Seconds a link with a 0.5 s retry delay may take to be back (gRPC's defaults: >= 8.4)."""


async def _until(check: Callable[[], bool], what: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)


async def _back_after_attempts(proxy: FaultProxy, server: LiveServer) -> LiveServer:
    """Start the stopped ``server`` again (same state, new port, the proxy pointed at it)
    right after the proxy has turned away ``FAILED_ATTEMPTS`` more connections."""
    before = proxy.connections
    await _until(
        lambda: proxy.connections - before >= FAILED_ATTEMPTS, "gRPC's reconnect attempts", 60
    )
    again = LiveServer(replace(server.config, listen="127.0.0.1:0"))
    await again.start()
    assert again.server is not None
    proxy.upstream_port = again.server.port
    return again


async def test_a_site_is_back_within_retry_max_delay_after_an_outage(tmp_path: Path) -> None:
    # Prepare: a global server behind a proxy, and a site of it with one robot
    top = LiveServer(ServerConfig(state_dir=tmp_path / "global", listen="127.0.0.1:0",
                                  rounds=2, min_clients=1, **WEIGHTED))  # fmt: skip
    await top.start()
    await top.publish_initial(make_model(0))
    assert top.server is not None
    proxy = FaultProxy(top.server.port)
    await proxy.start()
    link = UpstreamConfig(address=f"127.0.0.1:{proxy.port}", token_file=top.token_file("site-a"),
                          poll=2.0, call_timeout=2.0, retry_max_delay=0.5)  # fmt: skip
    site = LiveServer(ServerConfig(state_dir=tmp_path / "a", listen="127.0.0.1:0",
                                   upstream=link, **WEIGHTED))  # fmt: skip
    await site.start()
    try:
        await _until(lambda: site.store.latest_version() == 0, "the site adopts v0", 30)
        # Execute: the global server goes down; the site's robot finishes its round meanwhile
        # (the site seals it and keeps trying to send it); the global server comes back
        async with site.client("a1") as robot:
            await robot.join()
            model = await robot.wait_for_model(-1, timeout=30)
            step = {k: np.asarray(v, np.float32) + 0.5 for k, v in model.weights.items()}
            await top.stop()
            await robot.push(step, base_version=0, num_samples=10)
            top = await _back_after_attempts(proxy, top)
        back = time.monotonic()
        await _until(
            lambda: (
                top.coordinator.status().pending_updates == 1
                or (top.store.latest_version() or 0) >= 1
            ),
            "the site's aggregate at the global server",
            60,
        )
        took = time.monotonic() - back
    finally:
        await site.stop()
        await top.stop()
        await proxy.stop()
    # Assert
    assert took < BACK_WITHIN, f"the site's aggregate arrived {took:.1f} s after the outage"


async def test_a_robot_is_back_within_its_retry_max_delay_after_an_outage(tmp_path: Path) -> None:
    # Prepare: a server behind a proxy, and a robot whose retries are at most 0.5 s apart
    server = LiveServer(ServerConfig(state_dir=tmp_path / "s", listen="127.0.0.1:0"))
    await server.start()
    assert server.server is not None
    proxy = FaultProxy(server.server.port)
    await proxy.start()
    retry = RetryPolicy(initial=0.05, max_delay=0.5, max_elapsed=120.0)
    robot = FederationClient(f"127.0.0.1:{proxy.port}", "r1", retry=retry, call_timeout=2.0,
                             credentials=server.credentials("r1"))  # fmt: skip
    try:
        await robot.join()
        # Execute: the server goes down while the robot asks for its status (retrying)
        await server.stop()
        status = asyncio.create_task(robot.status())
        server = await _back_after_attempts(proxy, server)
        back = time.monotonic()
        await asyncio.wait_for(status, 60)
        took = time.monotonic() - back
    finally:
        await robot.close()
        await server.stop()
        await proxy.stop()
    # Assert
    assert took < BACK_WITHIN, f"the robot's call succeeded {took:.1f} s after the outage"
