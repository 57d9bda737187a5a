"""``pip install 'fedrl[server]'`` is enough for a server: no torch, rclpy, pybullet, ...

Two halves: the extra's requirements (from pyproject.toml, what pip installs) hold none of the
robot side's heavy packages, and a real ``fedserver`` process in which importing any of them
fails completes a federated round.
"""

from __future__ import annotations

import asyncio
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from fed_helpers import FAST_RETRY, make_model

from fedclient.client import ClientCredentials, FederationClient
from fedserver.auth import CredentialDB
from fedserver.process import ServerProcess

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "gymnasium", "pybullet", "rclpy", "can", "cantools", "matplotlib")
"""Top-level modules of the robot side and the tools, none of which a server may need."""
HEAVY_DISTRIBUTIONS = ("torch", "gymnasium", "pybullet", "python-can", "cantools", "matplotlib")


def _requirements(*extras: str) -> set[str]:
    """Distribution names ``fedrl[extras]`` installs (base dependencies included), following
    extras that name other extras (``fedrl[server,client]``)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    specs, todo, seen = list(project["dependencies"]), list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for spec in project["optional-dependencies"][extra]:
            others = re.fullmatch(r"fedrl\[(.*)\]", spec.strip())
            if others:
                todo += others.group(1).split(",")
            else:
                specs.append(spec)
    names = [re.match(r"[A-Za-z0-9_.-]+", spec) for spec in specs]
    return {n.group(0).lower() for n in names if n is not None}


def test_the_server_extra_requires_nothing_of_the_robot_side() -> None:
    server = _requirements("server")
    assert "prometheus-client" in server and "grpcio" in server
    assert not [d for d in server if d in HEAVY_DISTRIBUTIONS or d.startswith("ros-")]
    assert {"torch", "pybullet"} <= _requirements("all")  # the check can see them at all


_BLOCKER = """
import atexit, importlib.abc, json, os, sys

HEAVY = {heavy!r}


class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in HEAVY:
            raise ModuleNotFoundError(f"{{name}} is blocked: a server must not need it", name=name)
        return None


sys.meta_path.insert(0, Blocked())
report = os.environ["FEDRL_IMPORT_REPORT"]
atexit.register(lambda: open(report, "w").write(json.dumps(sorted(sys.modules))))
"""


@pytest.mark.asyncio
async def test_a_server_without_the_robot_side_completes_a_round(tmp_path: Path) -> None:
    # Prepare: a fedserver process in which importing torch, rclpy, pybullet, ... fails
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_BLOCKER.format(heavy=HEAVY))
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
