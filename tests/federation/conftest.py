"""Fixtures: a real gRPC federation server on 127.0.0.1 (ephemeral port), in-process or as a
subprocess."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from fed_helpers import LiveServer, ServerProcess

from fedserver.config import ServerConfig


@pytest.fixture
def server_factory(
    tmp_path: Path,
) -> Callable[..., Any]:
    """``async with server_factory(rounds=2, ...) as srv`` starts and stops a LiveServer."""

    @asynccontextmanager
    async def factory(**overrides: Any) -> AsyncIterator[LiveServer]:
        overrides.setdefault("state_dir", tmp_path / "state")
        overrides.setdefault("listen", "127.0.0.1:0")
        srv = LiveServer(ServerConfig(**overrides))
        await srv.start()
        try:
            yield srv
        finally:
            await srv.stop()

    return factory


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[Callable[[list[str]], ServerProcess]]:
    procs: list[ServerProcess] = []

    def factory(args: list[str]) -> ServerProcess:
        p = ServerProcess(args, tmp_path)
        procs.append(p)
        return p

    yield factory
    for p in procs:
        if p.proc is not None and p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait(timeout=10)
