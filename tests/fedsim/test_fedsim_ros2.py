"""fedsim --bridge ros2: the whole fleet through ROS 2, each robot the PyBullet arena behind
ROS 2 topics in a process of its own, driven through the ros2 bridge on its simulated clock."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from fedclient.config import load_robot_config
from fedsim.specs import FleetSpec, ros2_bridge, standin_args

ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "PYTHONUNBUFFERED": "1"}


@pytest.mark.slow
def test_a_fleet_trains_and_evaluates_through_ros2(tmp_path: Path) -> None:
    # Execute: two federated robots, each on its own ROS 2 stand-in with command latency
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "fedsim", "--agents", "2", "--bridge", "ros2", "--episodes", "4",
         "--round-every", "2", "--eval-episodes", "3", "--max-episode-steps", "30",
         "--task", "range_rays=8", "--standin", "latency=0.05", "--out", str(out)],
        env=ENV, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    # Assert: the run finished like a sim run, and every robot really went through ROS 2
    assert result.returncode == 0, result.stderr[-3000:]
    (config,) = json.loads((out / "summary.json").read_text())["configurations"].values()
    assert config["agents"] == 2 and config["eval_episodes"] == 6
    for aid in ("agent-1", "agent-2"):
        cfg = load_robot_config(out / "configs" / f"{aid}.toml")
        assert cfg.bridge_type == "ros2" and cfg.bridge_options["use_sim_time"] is True
        rows = (out / "agents" / aid / "train.jsonl").read_text().splitlines()
        assert len(rows) == 4
        assert len((out / "agents" / aid / "eval.jsonl").read_text().splitlines()) == 3
        log = (out / "agents" / aid / f"{aid}-robot.log").read_text()
        assert "pybullet world serving /fedsim_" in log


def test_ros2_fleet_files_match_the_task() -> None:
    spec = FleetSpec(
        name="x", bridge_type="ros2", task={"range_rays": 8, "control_period": 0.25},
        standin={"latency": 0.08, "robot": "diffbot"},
    )  # fmt: skip
    bridge = ros2_bridge(spec, "maze", 7, "/fleet_a")
    assert (bridge["period"], bridge["rays"], bridge["layout"]) == (0.25, 8, "maze")
    assert bridge["clock_topic"] == "/fleet_a/clock" and bridge["robot_radius"] == 0.19
    args = standin_args(spec, "maze", 7, "/fleet_a")
    assert args[args.index("--rays") + 1] == "8" and args[args.index("--latency") + 1] == "0.08"
    assert "--strict" in args
    assert args[args.index("--operator") + 1] == "2"  # (a stuck base is carried free)
    spec_alone = FleetSpec(name="x", bridge_type="ros2", standin={"operator": 0})
    alone = standin_args(spec_alone, "maze", 7, "/fleet_a")
    assert alone[len(alone) - 1 - alone[::-1].index("--operator") + 1] == "0"  # (the last wins)
    with pytest.raises(ValueError, match="--standin: unknown option"):
        FleetSpec(name="x", bridge_type="ros2", standin={"lag": 1})
    with pytest.raises(ValueError, match="--standin needs --bridge ros2"):
        FleetSpec(name="x", standin={"latency": 0.1})
    with pytest.raises(ValueError, match="--bridge type must be one of"):
        FleetSpec(name="x", bridge_type="can")
