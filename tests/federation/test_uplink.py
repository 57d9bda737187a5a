"""The links to a server, a site's (``fedserver.uplink``) and a robot's (``fedclient``), over
real gRPC on 127.0.0.1 through ``FaultProxy``: how soon they are back after an outage, and
transfers over a link slower than ``call_timeout`` allows for a whole model; and a site's
link closed while it commits an upstream version.

The outage tests count gRPC's own connection attempts at the proxy (each one is a connection
the proxy accepts and resets, the server behind it being down). gRPC waits 1 s after the
first failed attempt, then 1.6 times longer after each (jitter 20%, up to 120 s), so after
six failures its next attempt is at least 8.4 s away: the server comes back right after the
sixth, and a link still on gRPC's defaults needs that long, one whose backoff is tied to its
retry delay (0.5 s here) about a second.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from faultproxy import FaultProxy
from fed_helpers import LiveServer, make_model

from fedclient.client import FederationClient, GlobalModel, RetryPolicy
from fedrl.wire import SMALL_EXCHANGE_BYTES
from fedserver.config import ServerConfig, UpstreamConfig
from fedserver.upstream import Upstream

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


SLOW_DELAY = 0.1
"""Seconds FaultProxy holds each read of at most 64 KiB: about 0.6 MB/s, less with gRPC's
flow control (a 1 MB model takes ~2 s each way; measured 1.9 s)."""
SLOW_RATE = 250_000.0
"""The ``min_transfer_rate`` the slow-link tests give: well below the link's."""


async def test_a_site_moves_a_model_over_a_link_slower_than_call_timeout(tmp_path: Path) -> None:
    # Prepare: a 1 MB model; the site's link to the global server moves it in about 2 s, but
    # a call may take 0.5 s (plus, for a download, its long-poll of 0.5 s), plus the model's
    # bytes at 250 kB/s (4 s)
    initial = {"big": np.random.default_rng(0).standard_normal(250_000).astype(np.float32)}
    top = LiveServer(ServerConfig(state_dir=tmp_path / "global", listen="127.0.0.1:0",
                                  rounds=2, min_clients=1, **WEIGHTED))  # fmt: skip
    await top.start()
    await top.publish_initial(initial)
    assert top.server is not None
    proxy = FaultProxy(top.server.port)
    await proxy.start()
    proxy.delay = SLOW_DELAY
    link = UpstreamConfig(address=f"127.0.0.1:{proxy.port}", token_file=top.token_file("site-a"),
                          poll=0.5, call_timeout=0.5, retry_max_delay=0.5,
                          min_transfer_rate=SLOW_RATE)  # fmt: skip
    site = LiveServer(ServerConfig(state_dir=tmp_path / "a", listen="127.0.0.1:0",
                                   upstream=link, **WEIGHTED))  # fmt: skip
    await site.start()
    try:
        # Execute: the site downloads v0, its robot trains on it, the site uploads the round
        async with site.client("a1") as robot:
            await robot.join()
            model = await robot.wait_for_model(-1, timeout=30)
            step = {k: np.asarray(v, np.float32) + 0.5 for k, v in model.weights.items()}
            await robot.push(step, base_version=0, num_samples=10)
        await _until(
            lambda: (top.store.latest_version() or 0) >= 1,
            "the site's aggregate committed by the global server",
            30,
        )
        v1 = top.store.load_model(1)
    finally:
        await site.stop()
        await top.stop()
        await proxy.stop()
    # Assert: the global's v1 is the site's round (one robot: its update)
    np.testing.assert_allclose(np.asarray(v1["big"], np.float32), initial["big"] + 0.5, rtol=1e-6)


async def test_a_robot_moves_a_model_over_a_link_slower_than_call_timeout(tmp_path: Path) -> None:
    # Prepare: a 600 kB model; the robot's link moves it in about 1.3 s, but a call may take
    # 0.5 s (plus its long-poll), plus the model's bytes at 250 kB/s (2.4 s)
    initial = {"big": np.random.default_rng(0).standard_normal(150_000).astype(np.float32)}
    server = LiveServer(ServerConfig(state_dir=tmp_path / "s", listen="127.0.0.1:0", rounds=4))
    await server.start()
    await server.publish_initial(initial)
    assert server.server is not None
    proxy = FaultProxy(server.server.port)
    await proxy.start()
    proxy.delay = SLOW_DELAY

    def robot(small_exchange_bytes: int) -> FederationClient:
        retry = RetryPolicy(initial=0.05, max_delay=0.5, max_elapsed=10.0)
        return FederationClient(f"127.0.0.1:{proxy.port}", "r1", retry=retry, call_timeout=0.5,
                                min_transfer_rate=SLOW_RATE, credentials=server.credentials("r1"),
                                small_exchange_bytes=small_exchange_bytes)  # fmt: skip

    try:
        # Execute: download, upload (UploadUpdate), both in one call (ExchangeSmall), then
        # both in one streamed call (Exchange); each long-poll (0.2 s) ends at once
        async with robot(SMALL_EXCHANGE_BYTES) as small:
            await small.join()
            model = await small.pull()
            assert model is not None
            step = {k: np.asarray(v, np.float32) + 1 for k, v in model.weights.items()}
            await small.push(step, base_version=0, num_samples=1)
            step = {k: v + 1 for k, v in step.items()}
            _, second = await small.push_and_pull(step, base_version=1, num_samples=1, wait=0.2)
        async with robot(0) as streamed:
            step = {k: v + 1 for k, v in step.items()}
            _, third = await streamed.push_and_pull(step, base_version=2, num_samples=1, wait=0.2)
    finally:
        await server.stop()
        await proxy.stop()
    # Assert: every transfer went through
    assert isinstance(second, GlobalModel) and second.version == 2
    assert isinstance(third, GlobalModel) and third.version == 3
    np.testing.assert_allclose(np.asarray(third.weights["big"], np.float32), initial["big"] + 3)


async def test_closing_a_site_while_it_commits_a_version_waits_for_the_commit(
    tmp_path: Path,
) -> None:
    # Prepare: a site at v0 whose store holds its next version's commit (in the worker
    # thread Coordinator.adopt runs it in) until the test lets it go
    top = LiveServer(ServerConfig(state_dir=tmp_path / "global", listen="127.0.0.1:0",
                                  rounds=2, min_clients=1, **WEIGHTED))  # fmt: skip
    await top.start()
    await top.publish_initial(make_model(0))
    link = UpstreamConfig(address=top.target, token_file=top.token_file("site-a"), poll=2.0,
                          retry_max_delay=0.5)  # fmt: skip
    site = LiveServer(ServerConfig(state_dir=tmp_path / "a", listen="127.0.0.1:0",
                                   upstream=link, **WEIGHTED))  # fmt: skip
    assert site.upstream is not None
    await site.start()
    committing, release, committed = threading.Event(), threading.Event(), threading.Event()
    commit = site.store.commit_version

    def held_commit(*args: Any, **kwargs: Any) -> None:
        committing.set()
        release.wait(30)
        commit(*args, **kwargs)
        committed.set()

    try:
        await _until(lambda: site.store.latest_version() == 0, "the site adopts v0", 30)
        site.store.commit_version = held_commit  # type: ignore[method-assign]
        async with site.client("a1") as robot:  # the round that makes v1
            await robot.join()
            model = await robot.wait_for_model(-1, timeout=30)
            step = {k: np.asarray(v, np.float32) + 0.5 for k, v in model.weights.items()}
            await robot.push(step, base_version=0, num_samples=10)
        await _until(committing.is_set, "the site committing v1", 30)
        # Execute: close the site's link (as `fedserver` does at SIGTERM, before closing the
        # store); let the commit go on once close() has returned or had half a second
        closing = asyncio.create_task(site.upstream.close())
        await asyncio.wait({closing}, timeout=0.5)
        release.set()
        await closing
        seen = (committed.is_set(), site.coordinator.version, site.upstream.sealed)
    finally:
        release.set()
        await site.stop()
        await top.stop()
    # Assert: close() returned after the commit, and the site is at v1 with its round done
    assert seen == (True, 1, None)


async def test_a_site_closed_just_after_a_download_stops_its_long_poll(tmp_path: Path) -> None:
    # Prepare: a site link whose download answers at once ("nothing newer"), and whose wake
    # event, when the long-poll's cleanup cancels it, cancels the long-poll's own task: the
    # moment close() came in the CI run that hung (the download done, the cleanup waiting)
    token = tmp_path / "site.token"
    token.write_text("fedrl_site_token\n")
    upstream = Upstream(UpstreamConfig(address="127.0.0.1:1", token_file=token), tmp_path)
    poll: asyncio.Task[Any] | None = None

    class Link:
        async def download(self, after: int, wait: float, timeout: float, max_bytes: int) -> int:
            return after

    class Wake:
        def clear(self) -> None:
            pass

        async def wait(self) -> None:
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError:
                assert poll is not None
                poll.cancel()  # (close() cancelling the site's task, right now)
                raise

    upstream._wake = Wake()  # type: ignore[assignment]
    # Execute
    poll = asyncio.create_task(upstream._next_model(Link(), 3, wait=5.0))  # type: ignore[arg-type]
    await asyncio.wait({poll}, timeout=5)
    # Assert: the cancellation went through (it was swallowed, and the site's loop went on)
    assert poll.done() and poll.cancelled()
