"""Helpers shared by the tests: small models and a server process (the in-process
server, LiveServer, is in tests/live_server.py, shared with the client tests)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from live_server import FAST_RETRY, OPERATOR, LiveServer

from fedclient.client import ClientCredentials, FederationClient, RetryPolicy
from fedserver import process
from fedserver.auth import CredentialDB
from fedserver.store import UpdateRecord

__all__ = ["FAST_RETRY", "LiveServer", "Model", "ServerProcess", "make_model", "update_record"]

Model = dict[str, np.ndarray]


def update_record(update_id: str, client_id: str = "r") -> UpdateRecord:
    """The row of a trained update of round 1 on version 0, one sample, received now."""
    return UpdateRecord(
        update_id=update_id,
        client_id=client_id,
        round=1,
        base_version=0,
        num_samples=1,
        metrics={},
        received=time.time(),
    )


def make_model(seed: int = 0, scale: float = 1.0) -> Model:
    """A small two-layer model with deterministic float32 values."""
    rng = np.random.default_rng(seed)
    return {
        "fc1.weight": (rng.standard_normal((8, 4)) * scale).astype(np.float32),
        "fc1.bias": (rng.standard_normal(8) * scale).astype(np.float32),
        "fc2.weight": (rng.standard_normal((3, 8)) * scale).astype(np.float32),
    }


class ServerProcess(process.ServerProcess):
    """``fedserver`` run as a real subprocess in ``workdir`` (for SIGKILL / restart tests)."""

    def __init__(self, args: list[str], workdir: Path) -> None:
        super().__init__(args, log=workdir / "server.log", port_file=workdir / "port", cwd=workdir)
        self._tokens: dict[str, str] = {}

    @property
    def state_dir(self) -> Path:
        return Path(self.args[self.args.index("--state-dir") + 1])

    def credentials(self, client_id: str, role: str = "robot") -> ClientCredentials:
        """A token for ``client_id`` in the server's state dir (as `fedserver robots add`)."""
        if client_id not in self._tokens:
            db = CredentialDB(self.state_dir)
            try:
                self._tokens[client_id] = db.add(client_id, role)
            finally:
                db.close()
        return ClientCredentials(token=self._tokens[client_id])

    def client(
        self, client_id: str, *, retry: RetryPolicy = FAST_RETRY, call_timeout: float = 10.0
    ) -> FederationClient:
        return FederationClient(
            self.target,
            client_id,
            retry=retry,
            call_timeout=call_timeout,
            credentials=self.credentials(client_id),
        )

    async def publish_initial(self, model: Model) -> None:
        creds = self.credentials(OPERATOR, role="operator")
        async with FederationClient(
            self.target, OPERATOR, retry=FAST_RETRY, credentials=creds
        ) as op:
            await op.push(model, base_version=-1, num_samples=0, initial=True)
