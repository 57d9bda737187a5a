"""Fixtures shared by every test directory: an in-process federation server."""

from __future__ import annotations

import signal
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from live_server import LiveServer

from fedserver.config import ServerConfig


def pytest_configure(config: pytest.Config) -> None:
    """Give SIGINT its Python handler back if this run started with it ignored.

    A run started in the background of a shell without job control (``cmd &`` in a script,
    ``nohup``) ignores SIGINT, and every process it starts inherits that: the tests of what
    Ctrl-C does to ``fedclient`` and ``fedsim`` then fail for the run, not for the code (seen
    on 2026-12-18). A handler, unlike an ignored signal, is reset to the default in a child at
    ``exec``, so the children get SIGINT as from a terminal."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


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
