"""The Prometheus endpoint (--metrics-port) reports versions, clients, updates and bytes, and
the server process's CPU, memory and collector passes."""

from __future__ import annotations

import asyncio
import urllib.request
from pathlib import Path

import pytest
from fed_helpers import make_model

from fedclient.client import ClientCredentials, FederationClient, OutOfOrderError
from fedserver.auth import CredentialDB
from fedserver.config import ServerConfig
from fedserver.coordinator import Coordinator
from fedserver.metrics import Metrics
from fedserver.store import StateStore
from fedserver.strategies import make_strategy
from fedserver.transport import serve

pytestmark = pytest.mark.asyncio


def _scrape(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
        text = reply.read().decode()
    values = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            values[name] = float(value)
    return values


async def test_metrics_follow_a_round(tmp_path: Path) -> None:
    # Prepare: a server with metrics on an ephemeral 127.0.0.1 port
    config = ServerConfig(listen="127.0.0.1:0", state_dir=tmp_path, rounds=2, min_clients=1)
    metrics = Metrics(0)
    store = StateStore(tmp_path)
    coord = Coordinator(config, make_strategy("fedavg", {}), store, metrics=metrics)
    await coord.start()
    server = await serve(coord, config.listen, metrics=metrics)
    db = CredentialDB(tmp_path)
    robot, operator = db.add("m1"), db.add("admin", "operator")
    db.close()
    target = f"127.0.0.1:{server.port}"
    client = FederationClient(target, "m1", credentials=ClientCredentials(token=robot))
    admin = FederationClient(target, "admin", credentials=ClientCredentials(token=operator))
    try:
        # Execute: join, initial model, one update, one bad update
        await client.join()
        model = make_model(0)
        await admin.push(model, base_version=-1, num_samples=0, initial=True)
        await client.push(model, base_version=0, num_samples=5)
        await client.wait_for_model(0, timeout=10)
        with pytest.raises(OutOfOrderError, match="newer than the global model"):
            await client.push(model, base_version=9, num_samples=1)
        await asyncio.sleep(0.1)
        values = await asyncio.to_thread(_scrape, metrics.port or 0)
    finally:
        await client.close()
        await admin.close()
        await server.stop(0.2)
        await coord.close()
        store.close()
    # Assert
    nbytes = sum(a.nbytes for a in model.values())
    assert metrics.port and metrics.port > 0
    assert values["fedrl_global_version"] == 1
    assert values["fedrl_registered_clients"] == 1
    assert values["fedrl_updates_accepted_total"] == 1
    assert values["fedrl_bytes_received_total"] == nbytes
    assert values["fedrl_bytes_sent_total"] >= nbytes  # at least one download of version 1
    assert values['fedrl_requests_rejected_total{code="FAILED_PRECONDITION"}'] == 1
    assert values["fedrl_aggregation_seconds_count"] == 1
    # ... and what the server process spends
    assert values["process_cpu_seconds_total"] > 0
    assert values["process_resident_memory_bytes"] > 10 * 2**20
    assert values["process_open_fds"] > 0
    assert {f'python_gc_collections_total{{generation="{g}"}}' for g in "012"} <= set(values)
