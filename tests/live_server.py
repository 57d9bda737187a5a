"""A real federation server in the test's own process: coordinator + gRPC transport on
127.0.0.1 with an ephemeral port (the ``server_factory`` fixture, tests/conftest.py)."""

from __future__ import annotations

from typing import Any

from fedclient.client import FederationClient, RetryPolicy
from fedserver.config import ServerConfig
from fedserver.coordinator import Coordinator
from fedserver.store import StateStore
from fedserver.strategies import make_strategy
from fedserver.transport import RunningServer, serve

FAST_RETRY = RetryPolicy(initial=0.05, max_delay=0.5, max_elapsed=20.0)


class LiveServer:
    """An in-process server: coordinator + gRPC transport on an ephemeral port."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.store = StateStore(config.state_dir, sync_updates=config.sync_updates)
        self.coordinator = Coordinator(
            config, make_strategy(config.strategy, config.strategy_params), self.store
        )
        self.server: RunningServer | None = None

    @property
    def target(self) -> str:
        assert self.server is not None
        return f"127.0.0.1:{self.server.port}"

    async def start(self) -> None:
        await self.coordinator.start()
        self.server = await serve(self.coordinator, self.config.listen)

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop(grace=0.5)
        await self.coordinator.close()
        self.store.close()

    def client(self, client_id: str, **kwargs: Any) -> FederationClient:
        kwargs.setdefault("retry", FAST_RETRY)
        kwargs.setdefault("call_timeout", 10.0)
        return FederationClient(self.target, client_id, **kwargs)
