"""The robot program over every CAN profile: a short federated ``fedclient run`` against an
in-process server, and a model trained in the PyBullet simulator evaluated with
``fedclient eval`` on each stand-in base. Both run ``fedclient.cli.main`` in this process (the
virtual bus connects buses of one process only), with the stand-in base in a thread."""

from __future__ import annotations

import asyncio
import json
import signal
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("can")
pytest.importorskip("canopen")

from can_rig import CIA402, PERIOD, rig_on

import fedclient.cli
from fedclient.learner.ddqn import DQNAgent, DQNConfig

PROFILES = ["dbc", "agilex", "cia402"]


def _robot_toml(
    path: Path,
    *,
    rid: str,
    out: Path,
    bridge: dict[str, Any],
    server: str = "",
    token_file: Path | None = None,
) -> Path:
    lines = [
        f'[robot]\nid = "{rid}"\nseed = 3\nout = "{out}"',
        f'[server]\naddress = "{server}"\ntoken_file = "{token_file}"' if server else "",
        "[train]\nepisodes_per_round = 1\neval_episodes = 1\nmax_episode_steps = 4",
        "[learner]\nburn_in = 4\nbatch_size = 4",
        f"[task]\ncontrol_period = {PERIOD}",
        "[bridge]",
        *(f"{k} = {json.dumps(v)}" for k, v in bridge.items()),
    ]
    path.write_text("\n".join(line for line in lines if line) + "\n")
    return path


def _can_section(kind: str, channel: str) -> dict[str, Any]:
    section: dict[str, Any] = {"type": "can", "profile": kind, "interface": "virtual"}
    section.update(channel=channel, period=PERIOD, odom_timeout=2.0)
    return {**section, **(CIA402 if kind == "cia402" else {})}


@pytest.fixture
def quiet_signals(monkeypatch: pytest.MonkeyPatch) -> None:
    """``fedclient.cli.main`` installs a SIGTERM handler: only possible on the main thread."""
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # what fedclient.cli calls


@pytest.mark.asyncio
@pytest.mark.parametrize("kind", PROFILES)
async def test_a_federated_run_over_the_profile(
    kind: str, tmp_path: Path, server_factory: Any, quiet_signals: None
) -> None:
    async with server_factory(rounds=1, min_clients=1) as srv:
        # the operator's part: the initial model (the robot's network) and its token
        await srv.publish_initial(DQNAgent((7,), 3, DQNConfig()).get_weights())
        with rig_on(kind, cmd_timeout=0.5) as rig:
            config = _robot_toml(
                tmp_path / "robot.toml",
                rid=f"{kind}-robot",
                out=tmp_path / "out",
                bridge=_can_section(kind, rig.channel),
                server=srv.target,
                token_file=srv.token_file(f"{kind}-robot"),
            )
            code = await asyncio.to_thread(fedclient.cli.main, ["run", "--config", str(config)])
            version = srv.coordinator.version
            moved = rig.base.state.x != 0.0 or rig.base.state.yaw != 0.0
    assert code == 0
    assert version == 1  # the server aggregated this robot's update
    assert (tmp_path / "out" / "model.npz").exists()
    assert moved


@pytest.fixture(scope="module")
def sim_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model trained in the PyBullet arena (a few short episodes)."""
    pytest.importorskip("pybullet")
    out = tmp_path_factory.mktemp("sim")
    config = _robot_toml(out / "sim.toml", rid="sim-robot", out=out, bridge={"type": "sim"})
    assert fedclient.cli.main(["train", "--config", str(config), "--episodes", "3"]) == 0
    return out / "model.npz"


@pytest.mark.parametrize("kind", PROFILES)
def test_a_sim_trained_model_evaluates_over_the_profile(
    kind: str, tmp_path: Path, sim_model: Path
) -> None:
    with rig_on(kind, cmd_timeout=0.5) as rig:
        config = _robot_toml(
            tmp_path / "robot.toml",
            rid=f"{kind}-robot",
            out=tmp_path / "out",
            bridge=_can_section(kind, rig.channel),
        )
        argv = ["eval", "--config", str(config), "--model", str(sim_model)]
        code = fedclient.cli.main([*argv, "--episodes", "1", "--out", str(tmp_path / "eval")])
        commands = len(rig.commands)
    assert code == 0
    rows = (tmp_path / "eval" / "eval.jsonl").read_text().splitlines()
    assert len(rows) == 1
    assert all(json.loads(r)["steps"] >= 1 for r in rows)
    assert commands > 0
