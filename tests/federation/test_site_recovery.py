"""A site whose newest model file is damaged at start takes its upstream's version again,
and never publishes one of its own (real gRPC on 127.0.0.1: a global server and a site)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
from fed_helpers import LiveServer, make_model

from fedserver.config import ServerConfig, UpstreamConfig


def _site(top: LiveServer, state: Path) -> ServerConfig:
    link = UpstreamConfig(
        address=top.target, token_file=top.token_file("site-a"), poll=1.0, retry_max_delay=0.5
    )
    return ServerConfig(state_dir=state, listen="127.0.0.1:0", upstream=link, min_clients=1)


async def _until_version(srv: LiveServer, version: int) -> None:
    for _ in range(300):  # (bounded: 30 s)
        if srv.coordinator.version >= version:
            return
        await asyncio.sleep(0.1)
    raise AssertionError(f"the site did not reach version {version}")


async def test_a_site_with_a_damaged_newest_version_takes_its_upstreams_again(
    tmp_path: Path,
) -> None:
    # Prepare: a global server of 3 rounds and one site; one round through the site (v1);
    # the site stops and its copy of v1 is damaged on disk
    initial = make_model(0)
    top = LiveServer(ServerConfig(state_dir=tmp_path / "global", listen="127.0.0.1:0", rounds=3))
    await top.start()
    try:
        await top.publish_initial(initial)
        config = _site(top, tmp_path / "site")
        site = LiveServer(config)
        await site.start()
        try:
            async with site.client("r") as robot:
                await robot.join()
                v0 = await robot.wait_for_model(-1, timeout=30)
                moved = {k: np.add(v, np.float32(1.0)) for k, v in v0.weights.items()}
                await robot.push(moved, base_version=0, num_samples=1)
            await _until_version(site, 1)
        finally:
            await site.stop()
        damaged = tmp_path / "site" / "models" / "v00000001.fedrlt"
        raw = bytearray(damaged.read_bytes())
        raw[-8:] = b"\xff" * 8
        damaged.write_bytes(bytes(raw))
        # Execute: restart the site; a robot trains the next round on what it serves
        site = LiveServer(config)
        await site.start()
        try:
            at_start = site.coordinator.version
            await _until_version(site, 1)
            async with site.client("r") as robot:
                await robot.join()
                served = await robot.wait_for_model(0, timeout=30)
                moved = {k: np.add(v, np.float32(1.0)) for k, v in served.weights.items()}
                await robot.push(moved, base_version=served.version, num_samples=1)
                following = await robot.wait_for_model(served.version, timeout=30)
        finally:
            await site.stop()
        global_v1 = top.store.load_model(1)
        global_versions = top.store.latest_version()
    finally:
        await top.stop()
    # Assert: the site served the intact v0 under its own number, then the global's v1
    # (not a v2 of its own), and its next round reached the global server
    assert at_start == 0
    assert served.version == 1
    for name in initial:
        np.testing.assert_array_equal(served.weights[name], global_v1[name])
    assert following.version == 2 and global_versions == 2
