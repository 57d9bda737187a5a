"""``pip install 'fedrl[server]'`` is enough for a server: no torch, rclpy, pybullet, ...

Two halves: the extra's requirements (from pyproject.toml, what pip installs) hold none of the
robot side's heavy packages, and a real ``fedserver`` process in which importing any of them
fails completes a federated round.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from fed_helpers import FAST_RETRY, make_model
from isolation import blocking_site, requirements

from fedclient.client import ClientCredentials, FederationClient
from fedserver.auth import CredentialDB
from fedserver.process import ServerProcess

HEAVY = ("torch", "gymnasium", "pybullet", "rclpy", "can", "cantools", "matplotlib", "tensorboard")
"""Top-level modules of the robot side and the tools, none of which a server may need."""
HEAVY_DISTRIBUTIONS = (
    "torch",
    "gymnasium",
    "pybullet",
    "python-can",
    "cantools",
    "matplotlib",
    "tensorboard",
)
"""``tensorboard`` included: ``fedserver --tensorboard`` imports it only when asked."""


def test_the_server_extra_requires_nothing_of_the_robot_side() -> None:
    server = requirements("server")
    assert "prometheus-client" in server and "grpcio" in server
    assert not [d for d in server if d in HEAVY_DISTRIBUTIONS or d.startswith("ros-")]
    assert {"torch", "pybullet"} <= requirements("all")  # the check can see them at all


@pytest.mark.asyncio
async def test_a_server_without_the_robot_side_completes_a_round(tmp_path: Path) -> None:
    # Prepare: a fedserver process in which importing torch, rclpy, pybullet, ... fails
    site = blocking_site(tmp_path / "site", HEAVY)
    report = tmp_path / "imported.json"
    db = CredentialDB(tmp_path / "state")  # the operator's provisioning, before the server
    robot, admin = db.add("robot"), db.add("admin", "operator")
    db.close()
    server = ServerProcess(
        ["--listen", "127.0.0.1:0", "--rounds", "1", "--min-clients", "1",
         "--state-dir", str(tmp_path / "state"), "--exit-when-done"],
        log=tmp_path / "server.log", port_file=tmp_path / "port",
        env={"PYTHONPATH": str(site), "FEDRL_IMPORT_REPORT": str(report)},
    )  # fmt: skip
    await asyncio.to_thread(server.start)
    client = FederationClient(
        server.target,
        "robot",
        retry=FAST_RETRY,
        call_timeout=10,
        credentials=ClientCredentials(token=robot),
    )
    operator = FederationClient(
        server.target, "admin", retry=FAST_RETRY, credentials=ClientCredentials(token=admin)
    )
    try:
        # Execute: an initial model (the operator's), one update, the final model, leave
        initial = make_model(0)
        await client.join()
        await operator.push(initial, base_version=-1, num_samples=0, initial=True)
        update = {k: v + np.float32(1.0) for k, v in initial.items()}
        await client.push(update, base_version=0, num_samples=5)
        final = await client.wait_for_model(0, timeout=30)
        await client.leave("done")
    finally:
        await client.close()
        await operator.close()
        assert server.proc is not None
        code = server.proc.wait(timeout=30)  # --exit-when-done: every client has left
        server.kill()
    # Assert: the round completed in a process that never imported the robot side
    assert code == 0, server.log.read_text()[-2000:]
    assert final.run_complete and final.version == 1
    np.testing.assert_array_equal(final.weights["fc1.bias"], update["fc1.bias"])
    imported = json.loads(report.read_text())
    assert "fedserver.coordinator" in imported  # the report is the server's own
    assert [m for m in imported if m.split(".")[0] in HEAVY] == []
    assert "event=aggregated version=1" in server.log.read_text()
