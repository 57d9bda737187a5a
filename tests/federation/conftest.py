"""Fixtures: a real fedserver subprocess on 127.0.0.1 (the in-process ``server_factory`` is in
tests/conftest.py), a fleet CA, servers requiring robot certificates (mTLS), and a state
store of its own."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fed_helpers import ServerProcess

from fedserver.certs import init_ca
from fedserver.store import StateStore


@pytest.fixture
def store(tmp_path: Path) -> Iterator[StateStore]:
    opened = StateStore(tmp_path / "state")
    try:
        yield opened
    finally:
        opened.close()


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[Callable[[list[str]], ServerProcess]]:
    procs: list[ServerProcess] = []

    def factory(args: list[str]) -> ServerProcess:
        p = ServerProcess(args, tmp_path)
        procs.append(p)
        return p

    yield factory
    for p in procs:
        p.kill()


@pytest.fixture(scope="session")
def fleet_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA directory (ca.pem, server.pem/.key for localhost and 127.0.0.1)."""
    directory = tmp_path_factory.mktemp("certs")
    init_ca(directory, ["localhost", "127.0.0.1"], force=True)
    return directory


@pytest.fixture
def mtls_server(server_factory: Any, fleet_ca: Path) -> Callable[..., Any]:
    """``async with mtls_server(rounds=...) as srv``: a server requiring robot certificates."""

    def factory(**overrides: Any) -> Any:
        return server_factory(
            tls_cert=fleet_ca / "server.pem",
            tls_key=fleet_ca / "server.key",
            client_ca=fleet_ca / "ca.pem",
            **overrides,
        )

    return factory
