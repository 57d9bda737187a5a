"""fedsim --backend ray: robots as Ray actors on a two-node cluster started on this machine.

The cluster (``tests/ray_rig.py``) lives in a private namespace whose only interface is loopback;
one cluster serves every test of the module (Ray takes seconds to start). The node-kill test
runs last and starts the lost node again.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
from ray_rig import HEAD, Cluster, Namespace, alive, ppid, ray_env
from tb_helpers import scalars

pytest.importorskip("ray")

ENV_FLEET = [
    "--agents", "2", "--episodes", "4", "--round-every", "2", "--eval-episodes", "3",
    "--max-episode-steps", "40", "--learner", "burn_in=64", "--layouts", "default,corridor",
    "--eval-layout", "maze", "--speeds", "1,0.5", "--delays", "0,0.05", "--malicious", "1",
    "--attack", "scale", "--strategy", "median",
]  # fmt: skip


def _layout(root: Path) -> set[str]:
    """The files of a results directory, content-addressed names made generic."""
    return {
        re.sub(r"-[0-9a-f]{16}", "-*", p.relative_to(root).as_posix())
        for p in root.rglob("*")
        if p.is_file()
    }


def _ray_json(out: Path) -> dict[str, list[dict[str, Any]]]:
    jobs: dict[str, list[dict[str, Any]]] = json.loads((out / "ray.json").read_text())["jobs"]
    return jobs


def _finish(proc: subprocess.Popen[str], timeout: float = 300) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def _on_ray(cluster: Cluster, out: Path, *options: str) -> subprocess.Popen[str]:
    """``fedsim OPTIONS`` with its robots on the cluster, results in ``out``."""
    args = [*options, "--backend", "ray", "--ray-address", HEAD, "--out", str(out)]
    return cluster.fedsim(args, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)


def _staging_dirs(cluster: Cluster) -> list[Path]:
    return sorted((cluster.root / "tmp").glob("fedsim-*"))


@pytest.mark.slow
def test_a_fleet_on_two_nodes_writes_the_results_of_the_process_backend(
    ray_cluster: Cluster, tmp_path: Path
) -> None:
    # Execute: the same fleet (layouts, speeds, delays, an attacker, a robust strategy, an
    # evaluation elsewhere) on processes of this machine and on the Ray cluster, side by side
    local = subprocess.Popen(
        [sys.executable, "-m", "fedsim", *ENV_FLEET, "--out", str(tmp_path / "processes")],
        env=ray_env(ray_cluster.root), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
        text=True,
    )  # fmt: skip
    out, board = tmp_path / "ray", tmp_path / "tb"
    on_ray = _on_ray(ray_cluster, out, *ENV_FLEET, "--tensorboard", str(board))
    code, err = _finish(on_ray)
    assert code == 0, err[-3000:]
    code, local_err = _finish(local)
    assert code == 0, local_err[-3000:]
    # Assert: the same results directory and report, plus where each robot ran, the
    # server's certificate (the robots reach it over the cluster's network: TLS) and each
    # robot's TensorBoard run, which came back with its outputs
    certs = {f"server/certs/{name}" for name in ("ca.pem", "server.pem", "server.key")}
    events = {p for p in _layout(out) if "/tensorboard/events." in p}
    assert {p.split("/")[1] for p in events} == {"agent-1", "agent-2"}
    assert _layout(out) - events == _layout(tmp_path / "processes") | {"ray.json"} | certs
    # --tensorboard's directory: the server's run and each robot's, copied as they came back
    runs = {p.name: scalars(p) for p in board.iterdir()}
    assert set(runs) == {"agent-1", "agent-2", "server"}
    assert [s for s, _ in runs["server"]["round/participants"]] == [1, 2]
    assert all(len(runs[aid]["train/return"]) == 4 for aid in ("agent-1", "agent-2"))
    for aid in ("agent-1", "agent-2"):
        (event,) = (out / "agents" / aid / "tensorboard").iterdir()
        assert (board / aid / event.name).read_bytes() == event.read_bytes()
    # the fleet's progress, from the progress files as they came back
    assert "[agent-1] eval 3/3" in err and "[agent-2] eval 3/3" in err
    assert "[.] agent-1 finished" in err and "[.] agent-2-eval finished" in err
    summaries = [
        json.loads((d / "summary.json").read_text()) for d in (out, tmp_path / "processes")
    ]
    (ray_config,), (local_config,) = (s["configurations"].values() for s in summaries)
    assert ray_config.keys() == local_config.keys()
    assert ray_config["eval_episodes"] == local_config["eval_episodes"] == 6
    assert ray_config["strategy"] == "median" and set(ray_config["per_agent"]) == {
        "agent-1",
        "agent-2",
    }
    jobs = _ray_json(out)
    assert sorted(jobs) == ["agent-1", "agent-1-eval", "agent-2", "agent-2-eval"]
    assert all([a["outcome"] for a in attempts] == ["finished"] for attempts in jobs.values())
    assert jobs["agent-1"][0]["node_id"] != jobs["agent-2"][0]["node_id"]  # both nodes
    # the robots' logs and outputs came back from both nodes; their copies there are gone
    for aid in ("agent-1", "agent-2"):
        log = (out / "agents" / aid / "client.log").read_text()
        assert "round 2: pushed update" in log
        assert len((out / "agents" / aid / "train.jsonl").read_text().splitlines()) == 4
        assert "eval: 3 episodes" in (out / "agents" / aid / "eval.log").read_text()
    server_log = (out / "server" / "server.log").read_text()
    assert "event=aggregated version=2" in server_log
    # every robot, on either node, authenticated with its own token over TLS
    assert "tls=tls auth=token" in server_log and "request_rejected" not in server_log
    assert "tls=off auth=token" in (tmp_path / "processes" / "server" / "server.log").read_text()
    assert _staging_dirs(ray_cluster) == []


@pytest.mark.slow
def test_each_ros2_robot_starts_its_stand_in_on_its_own_node(
    ray_cluster: Cluster, tmp_path: Path
) -> None:
    pytest.importorskip("rclpy")
    out = tmp_path / "run"
    proc = _on_ray(
        ray_cluster, out, "--agents", "2", "--bridge", "ros2", "--episodes", "2",
        "--round-every", "1", "--eval-episodes", "2", "--max-episode-steps", "30",
        "--task", "range_rays=8",
    )  # fmt: skip
    code, err = _finish(proc)
    assert code == 0, err[-3000:]
    jobs = _ray_json(out)
    assert jobs["agent-1"][0]["node_id"] != jobs["agent-2"][0]["node_id"]
    for aid in ("agent-1", "agent-2"):
        log = (out / "agents" / aid / f"{aid}-robot.log").read_text()
        assert "pybullet world serving /fedsim_" in log  # the stand-in's log came back
        assert len((out / "agents" / aid / "eval.jsonl").read_text().splitlines()) == 2


def _robots(ns: Namespace) -> dict[int, str]:
    return {pid: cmd for pid, cmd in ns.processes().items() if "fedsim.robot" in cmd}


@pytest.mark.slow
def test_ctrl_c_stops_every_actor_and_robot(ray_cluster: Cluster, tmp_path: Path) -> None:
    # Prepare: a long run, interrupted once both robots train on their nodes
    out = tmp_path / "run"
    proc = _on_ray(ray_cluster, out, "--agents", "2", "--episodes", "400", "--round-every", "200")
    logs = [out / "agents" / aid / "client.log" for aid in ("agent-1", "agent-2")]
    try:
        for _ in range(900):  # bounded: 90 s, until both robots' logs say they joined
            if all(log.exists() and "joined" in log.read_text() for log in logs):
                break
            time.sleep(0.1)
        assert all("joined" in log.read_text() for log in logs)  # the logs come back live
        assert len(_robots(ray_cluster.ns)) == 2
        actors = [p for p, cmd in ray_cluster.ns.processes().items() if "_RobotActor" in cmd]
        assert len(actors) == 2
        fedsim = [p for p, cmd in ray_cluster.ns.processes().items() if "-m fedsim " in cmd]
        # Execute: Ctrl-C (SIGINT) to fedsim alone
        (pid,) = fedsim
        os.kill(pid, signal.SIGINT)
        code, err = _finish(proc, timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # Assert: fedsim says so and exits 130; no robot, stand-in or robot actor is left
    assert code == 130 and "interrupted" in err, err[-3000:]
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and (_robots(ray_cluster.ns) or any(map(alive, actors))):
        time.sleep(0.1)
    assert _robots(ray_cluster.ns) == {} and not any(map(alive, actors))
    assert _staging_dirs(ray_cluster) == []
    assert [a[-1]["outcome"] for a in _ray_json(out).values()] == ["stopped", "stopped"]


@pytest.mark.slow
def test_fedsim_paper_on_a_local_ray_instance_leaves_nothing_running(
    ray_root: Path, tmp_path: Path
) -> None:
    # Execute: the paper's protocol (a robot alone, then federated fleets) with no cluster
    # given: fedsim starts a Ray instance of its own, in a namespace of its own here
    root = Path(tempfile.mkdtemp(dir=ray_root))  # short: Ray's socket paths are under it
    ns = Namespace(root)
    try:
        out = tmp_path / "run"
        proc = ns.popen(
            [sys.executable, "-m", "fedsim", "paper", "--episodes", "2", "--round-every", "1",
             "--eval-episodes", "2", "--max-episode-steps", "30", "--backend", "ray",
             "--robot-cpus", "0.5", "--out", str(out)],
            root, env=ray_env(root), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        code, err = _finish(proc)
        assert code == 0, err[-3000:]
        time.sleep(0.5)
        left = ns.processes()
    finally:
        ns.close()
    # Assert: the whole report, every robot of every configuration on the local instance,
    # and nothing left running but the namespace's own first process
    configurations = json.loads((out / "summary.json").read_text())["configurations"]
    assert sorted(configurations) == ["1-agent-local", "2-agents-fedavg", "3-agents-fedavg"]
    assert configurations["1-agent-local"]["federated"] is False
    for name in configurations:
        record = json.loads((out / name / "ray.json").read_text())
        assert record["address"] == "local" and len(record["jobs"]) == int(name[0])
        assert all(a[-1]["outcome"] == "finished" for a in record["jobs"].values())
    assert (out / "report.md").exists()
    assert list(left) == [ns.init]


def _wait_for(condition: Any, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {seconds} s: {what}")
        time.sleep(0.1)


def _node_copy(cluster: Cluster, aid: str, name: str) -> bytes:
    """A file of robot ``aid``'s directory on its node (this machine, in the tests)."""
    (workdir,) = (cluster.root / "tmp").glob(f"fedsim-{aid}-*")
    return (workdir / "agents" / aid / name).read_bytes()


@pytest.mark.slow
def test_a_robot_whose_actor_or_node_dies_is_reported_and_resumes(
    ray_cluster: Cluster, tmp_path: Path
) -> None:
    # Prepare: two robots, one on each node, four rounds of two episodes, 2 s after each
    out = tmp_path / "run"
    proc = _on_ray(
        ray_cluster, out, "--agents", "2", "--episodes", "8", "--round-every", "2",
        "--eval-episodes", "2", "--max-episode-steps", "40", "--learner", "burn_in=64",
        "--delays", "2",
    )  # fmt: skip
    aids = ("agent-1", "agent-2")
    state = "checkpoint/run.json"
    try:
        # once fedsim's copy of each robot's first checkpoint is the one on its node...
        def copied() -> bool:
            local = [out / "agents" / a / state for a in aids]
            return all(p.exists() and p.read_bytes() == _node_copy(ray_cluster, a, state)
                       for p, a in zip(local, aids, strict=True))  # fmt: skip

        _wait_for(copied, 120, "fedsim's copies of both robots' checkpoints")
        jobs = _ray_json(out)
        pids = {a: ray_cluster.ns.host_pid(jobs[a][0]["pid"]) for a in aids}
        raylet = ray_cluster.worker_raylet()
        (lost_node,) = [a for a in aids if ppid(pids[a]) == raylet]
        (lost_actor,) = [a for a in aids if a != lost_node]
        # Execute: kill the head node's robot actor, and the worker node with the other robot
        os.kill(pids[lost_actor], signal.SIGKILL)
        ray_cluster.kill_worker()
        code, err = _finish(proc, timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
        ray_cluster.start_worker()  # for whatever runs next
    # Assert: both deaths reported, both robots restarted and resumed from their checkpoints
    assert code == 0, err[-3000:]
    jobs = _ray_json(out)
    for aid in aids:
        assert f"{aid}: its Ray actor on node 127.0.0.1" in err and f"{aid}: restarting it" in err
        outcomes = [a["outcome"] for a in jobs[aid]]
        assert len(outcomes) == 2 and outcomes[0].startswith("died: ") and outcomes[1] == "finished"
        log = (out / "agents" / aid / "client.log").read_text()
        assert "fedsim: its Ray actor" in log and "resuming from" in log
        assert len((out / "agents" / aid / "train.jsonl").read_text().splitlines()) == 8
    # the actor's replacement ran on the same node, the lost node's robot moved to the head
    assert jobs[lost_actor][1]["node_id"] == jobs[lost_actor][0]["node_id"]
    assert jobs[lost_node][1]["node_id"] != jobs[lost_node][0]["node_id"]
    assert "event=aggregated version=4" in (out / "server" / "server.log").read_text()
    # the only copy left on a node is the one on the lost node (lost with it)
    (left,) = _staging_dirs(ray_cluster)
    assert left.name.startswith(f"fedsim-{lost_node}-")
    shutil.rmtree(left)
