"""Fixtures shared by every test directory: an in-process federation server."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from live_server import LiveServer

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
