"""A real federation server in the test's own process: coordinator + gRPC transport on
127.0.0.1 with an ephemeral port (the ``server_factory`` fixture, tests/conftest.py).

It provisions credentials the way an operator does: ``client(ID)`` gets a token issued for
``ID`` in the server's state database (or, on an mTLS server, a certificate for ``ID`` from the
fleet's CA), and ``operator()`` an operator credential, which is what uploads the initial
model. Tests of what a stranger can do build their clients by hand."""

from __future__ import annotations

import asyncio
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from fedclient.client import ClientCredentials, FederationClient, RetryPolicy
from fedserver.auth import CredentialDB
from fedserver.config import ServerConfig
from fedserver.coordinator import Coordinator
from fedserver.store import StateStore
from fedserver.strategies import make_strategy
from fedserver.transport import (
    FederationServicer,
    RunningServer,
    add_federation_servicer,
    make_authenticator,
    serve,
)
from fedserver.upstream import Upstream

FAST_RETRY = RetryPolicy(initial=0.05, max_delay=0.5, max_elapsed=20.0)
OPERATOR = "operator"


class LiveServer:
    """An in-process server: coordinator + gRPC transport on an ephemeral port."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.store = StateStore(config.state_dir, sync_updates=config.sync_updates)
        self.coordinator = Coordinator(
            config, make_strategy(config.strategy, config.strategy_params), self.store
        )
        self.server: RunningServer | None = None
        self._tokens: dict[str, str] = {}
        self.upstream: Upstream | None = None
        """A site server's link to its upstream (``config.upstream`` set), as the CLI's."""
        if config.upstream is not None:
            self.upstream = Upstream(config.upstream, config.state_dir)
            self.upstream.attach(self.coordinator)

    @property
    def target(self) -> str:
        assert self.server is not None
        return f"127.0.0.1:{self.server.port}"

    async def start(self) -> None:
        await self.coordinator.start()
        self.server = await serve(self.coordinator, self.config.listen)
        if self.upstream is not None:
            await self.upstream.start()

    async def stop(self) -> None:
        if self.upstream is not None:
            await self.upstream.close()
        if self.server is not None:
            await self.server.stop(grace=0.5)
        await self.coordinator.close()
        self.store.close()

    # -- credentials --------------------------------------------------------------------------
    def token(self, client_id: str, role: str = "robot") -> str:
        """A token for ``client_id`` (issued once per server, like `fedserver robots add`)."""
        if client_id not in self._tokens:
            db = CredentialDB(self.config.state_dir)
            try:
                self._tokens[client_id] = db.add(client_id, role)
            finally:
                db.close()
        return self._tokens[client_id]

    def revoke(self, client_id: str) -> None:
        db = CredentialDB(self.config.state_dir)
        try:
            db.revoke(client_id)
        finally:
            db.close()
        self._tokens.pop(client_id, None)

    def credentials(self, client_id: str, role: str = "robot") -> ClientCredentials:
        """What robot ``client_id`` would be given to connect to this server."""
        ca = self.config.client_ca or (self.config.tls_cert and _ca_beside(self.config.tls_cert))
        tls_ca = Path(ca).read_bytes() if ca else None
        if self.config.auth_mode == "mtls":
            from fedserver.certs import issue_robot

            assert self.config.client_ca is not None
            paths = issue_robot(self.config.client_ca.parent, client_id, role=role)
            return ClientCredentials(
                tls_ca=tls_ca, tls_cert=paths.cert.read_bytes(), tls_key=paths.key.read_bytes()
            )
        token = None if self.config.auth_mode == "none" else self.token(client_id, role)
        return ClientCredentials(tls_ca=tls_ca, token=token)

    def token_file(self, client_id: str) -> Path:
        """A file holding ``client_id``'s token (for robot config files)."""
        path = self.config.state_dir.parent / "tokens" / f"{client_id}.token"
        path.parent.mkdir(exist_ok=True)
        path.write_text(self.token(client_id) + "\n")
        return path

    def metadata(self, client_id: str) -> tuple[tuple[str, str], ...]:
        """Call metadata carrying ``client_id``'s token (for raw stub calls)."""
        return (("authorization", f"Bearer {self.token(client_id)}"),)

    def channel(self) -> grpc.aio.Channel:
        """A raw channel to the server on a connection of its own, as another host's would be
        (plaintext: these servers listen on loopback)."""
        return grpc.aio.insecure_channel(
            self.target, options=[("grpc.use_local_subchannel_pool", 1)]
        )

    # -- clients ------------------------------------------------------------------------------
    def client(self, client_id: str, **kwargs: Any) -> FederationClient:
        kwargs.setdefault("retry", FAST_RETRY)
        kwargs.setdefault("call_timeout", 10.0)
        kwargs.setdefault("credentials", self.credentials(client_id))
        return FederationClient(self.target, client_id, **kwargs)

    def operator(self, **kwargs: Any) -> FederationClient:
        """A client holding the operator's credential."""
        kwargs.setdefault("credentials", self.credentials(OPERATOR, role="operator"))
        return self.client(OPERATOR, **kwargs)

    async def publish_initial(self, model: dict[str, np.ndarray]) -> None:
        """Upload ``model`` as version 0 with the operator's credential."""
        async with self.operator() as op:
            await op.push(model, base_version=-1, num_samples=0, initial=True)


def _ca_beside(cert: Path) -> Path | None:
    ca = Path(cert).parent / "ca.pem"
    return ca if ca.exists() else None


class CountingInterceptor(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """Counts a server's calls by method; ``without`` makes methods unknown to it
    (UNIMPLEMENTED), as on a server older than them."""

    def __init__(self, without: str | tuple[str, ...] = ()) -> None:
        self.without = (without,) if isinstance(without, str) else without
        self.calls: Counter[str] = Counter()
        self.order: list[str] = []
        """The methods called, in order."""

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        method = handler_call_details.method.rsplit("/", 1)[-1]
        self.calls[method] += 1
        self.order.append(method)
        if method in self.without:
            return None
        return await continuation(handler_call_details)


@asynccontextmanager
async def second_face(srv: LiveServer, interceptor: CountingInterceptor) -> AsyncIterator[str]:
    """Another gRPC server over ``srv``'s coordinator and credentials, behind
    ``interceptor``; yields its target."""
    server = grpc.aio.server(interceptors=[interceptor])
    servicer = FederationServicer(srv.coordinator, make_authenticator(srv.config), None)
    add_federation_servicer(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    try:
        yield f"127.0.0.1:{port}"
    finally:
        await server.stop(None)


@asynccontextmanager
async def running(config: ServerConfig) -> AsyncIterator[LiveServer]:
    """A started :class:`LiveServer` of ``config``, stopped at the end of the block."""
    srv = LiveServer(config)
    await srv.start()
    try:
        yield srv
    finally:
        await srv.stop()


async def until(check: Callable[[], object], what: str, timeout: float = 30.0) -> None:
    """Poll ``check()`` every 50 ms until it is true; fail naming ``what`` after ``timeout``."""
    for _ in range(int(timeout / 0.05)):
        if check():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")
