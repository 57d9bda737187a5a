"""fedsim's backends without a cluster: moving a job's files, the Ray actor's body run in this
process, the processes backend's helpers, and the backend options."""

from __future__ import annotations

import io
import json
import sys
import tarfile
import tempfile
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from fedsim.backends import Command, Job, transfer
from fedsim.backends.processes import ProcessBackend
from fedsim.backends.ray_node import RobotNode
from fedsim.backends.transfer import mirror, pack, stamp, unpack
from fedsim.cli import main
from fedsim.fleet import FleetProgress
from fedsim.launch import robot_job, wait_all
from fedsim.specs import FleetSpec


def _tree(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_a_jobs_files_travel_relative_to_the_run_directory(tmp_path: Path) -> None:
    # Prepare
    src, dst = tmp_path / "src", tmp_path / "dst"
    _tree(src, {"configs/a.toml": "x", "agents/a/model.npz": "m", "agents/a/client.log": "l",
                "agents/b/model.npz": "other"})  # fmt: skip
    # Execute
    data = pack(src, ["configs/a.toml", "agents/a", "missing"], exclude={"agents/a/client.log"})
    names = unpack(data, dst)
    # Assert: what was asked, without the excluded log, at the same relative paths
    assert sorted(names) == ["agents/a/model.npz", "configs/a.toml"]
    assert (dst / "agents" / "a" / "model.npz").read_text() == "m"
    assert (
        not (dst / "agents" / "a" / "client.log").exists() and not (dst / "agents" / "b").exists()
    )
    assert unpack(b"", dst) == []


def test_a_file_removed_while_its_job_is_packed_is_left_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a robot renames its temporary checkpoint into place just as it is packed
    _tree(tmp_path, {"agents/a/checkpoint/.state.tmp": "half", "agents/a/train.jsonl": "1\n"})
    listed = list(transfer._files(tmp_path, ["agents/a"], ()))
    (tmp_path / "agents/a/checkpoint/.state.tmp").rename(tmp_path / "agents/a/checkpoint/state")
    monkeypatch.setattr(transfer, "_files", lambda *_: iter(listed))
    # Execute
    names = unpack(pack(tmp_path, ["agents/a"]), tmp_path / "back")
    # Assert: what was still there travelled; the vanished file did not fail the pack
    assert listed == ["agents/a/checkpoint/.state.tmp", "agents/a/train.jsonl"]
    assert names == ["agents/a/train.jsonl"]


def test_unpacking_refuses_names_outside_the_run_directory(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        info = tarfile.TarInfo("../escaped")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(tarfile.OutsideDestinationError):
        unpack(buffer.getvalue(), tmp_path / "run")
    assert not (tmp_path / "escaped").exists()


def test_the_stamp_of_outputs_changes_with_them_and_ignores_the_logs(tmp_path: Path) -> None:
    _tree(tmp_path, {"agents/a/train.jsonl": "1\n", "agents/a/client.log": "x"})
    before = stamp(tmp_path, ["agents/a"], exclude={"agents/a/client.log"})
    (tmp_path / "agents" / "a" / "client.log").write_text("more log")
    assert stamp(tmp_path, ["agents/a"], exclude={"agents/a/client.log"}) == before
    (tmp_path / "agents" / "a" / "train.jsonl").write_text("1\n2\n")
    assert stamp(tmp_path, ["agents/a"], exclude={"agents/a/client.log"}) != before


def test_a_mirror_follows_growing_files_and_copies_a_rewritten_one_anew(tmp_path: Path) -> None:
    src, dst = tmp_path / "src", tmp_path / "dst"
    assert mirror(src, dst) == [] and not dst.exists()  # nothing written yet: nothing to do
    _tree(src, {"events.1": "abc", "run/events.2": "x"})
    assert mirror(src, dst) == ["events.1", "run/events.2"]
    # Execute: one file grows (an event file), the other is rewritten shorter
    with open(src / "events.1", "a") as fh:
        fh.write("def")
    assert mirror(src, dst) == ["events.1"]  # an unchanged file is left alone
    (src / "run" / "events.2").write_text("")
    (src / "events.1").write_text("XYZdefg")  # longer, but not what the copy began with
    # Assert
    assert mirror(src, dst) == ["events.1", "run/events.2"]
    assert (dst / "events.1").read_text() == "XYZdefg" and (dst / "run/events.2").read_text() == ""


def _spec(tmp_path: Path) -> FleetSpec:
    return FleetSpec(name="cfg", agents=1, episodes=2, round_every=1, tensorboard=str(tmp_path))


def test_a_robot_elsewhere_writes_tensorboard_among_its_outputs(tmp_path: Path) -> None:
    # Execute: agent-1's job on a backend that runs it in place (processes), and on one
    # that runs it in a copy elsewhere (Ray)
    here = robot_job(_spec(tmp_path / "tb"), 0, tmp_path / "here", "127.0.0.1", 1)
    away = robot_job(_spec(tmp_path / "tb"), 0, tmp_path / "away", "10.0.0.1", 1, in_place=False)
    # Assert: in place, straight into --tensorboard's directory; elsewhere, among its
    # outputs (as its file names them), copied into that directory as they come back
    board = str(tmp_path / "tb" / "cfg" / "agent-1")
    robot = [tomllib.loads((j.run_dir / "configs/agent-1.toml").read_text())["robot"]
             for j in (here, away)]  # fmt: skip
    assert robot[0]["tensorboard"] == board and here.mirrors == ()
    assert robot[1]["tensorboard"] == "../agents/agent-1/tensorboard"
    assert away.mirrors == (("agents/agent-1/tensorboard", board),)
    assert any(out == "agents/agent-1" for out in away.outputs)
    no_board = robot_job(FleetSpec(name="cfg", agents=1), 0, tmp_path / "none", "h", 1, None, False)
    assert no_board.mirrors == ()
    assert "tensorboard" not in (tmp_path / "none/configs/agent-1.toml").read_text()


def _json_job(run_dir: Path) -> Job:
    """A job made of standard modules: ``json.tool`` copies its input file into its output
    directory; its helper is a web server on 127.0.0.1 that runs until it is stopped."""
    return Job(
        label="x",
        name="agent-1",
        run_dir=run_dir,
        command=Command(
            args=("json.tool", "configs/in.json", "agents/agent-1/out.json"),
            log="agents/agent-1/client.log",
        ),
        helpers=(
            Command(
                args=("http.server", "--bind", "127.0.0.1", "0"),
                log="agents/agent-1/helper.log",
            ),
        ),
        inputs=("configs/in.json",),
        outputs=("agents/agent-1",),
    )


def _poll_until_done(node: RobotNode, offsets: dict[str, int]) -> tuple[int, dict[str, bytes]]:
    logs: dict[str, bytes] = {}
    for _ in range(300):  # bounded: 30 s
        code, chunks, _ = node.poll(offsets)
        for log, data in chunks.items():
            logs[log] = logs.get(log, b"") + data
            offsets[log] = offsets.get(log, 0) + len(data)
        if code is not None:
            return code, logs
        time.sleep(0.1)
    raise AssertionError("the job did not end")


@pytest.fixture(autouse=True)
def node_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The "node"'s temporary directory, where a robot actor copies its job."""
    (tmp_path / "node").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "node"))


def test_a_robot_actor_runs_its_job_in_a_copy_and_hands_back_outputs_and_logs(
    tmp_path: Path,
) -> None:
    # Prepare: fedsim's run directory, and the actor's body in this process
    run = tmp_path / "run"
    _tree(run, {"configs/in.json": '{"a": 1}'})
    job = _json_job(run)
    node = RobotNode(job)
    # Execute
    where = node.start(pack(run, job.inputs), b"")
    workdir, (helper,) = Path(str(where["workdir"])), node.helpers
    code, logs = _poll_until_done(node, {})
    outputs = node.outputs()
    # Assert: it ran in its own copy, its helper is stopped, the outputs come without logs
    assert code == 0 and where["adopted"] is False
    assert workdir.parent == tmp_path / "node"  # the node's temporary directory
    assert node.helpers == [] and helper.poll() is not None
    assert sorted(unpack(outputs, tmp_path / "back")) == ["agents/agent-1/out.json"]
    assert json.loads((tmp_path / "back/agents/agent-1/out.json").read_text()) == {"a": 1}
    assert set(logs) == {"agents/agent-1/client.log", "agents/agent-1/helper.log"}
    node.close()
    assert not workdir.exists()


def test_a_replacement_actor_on_the_same_node_adopts_the_directory(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _tree(run, {"configs/in.json": '{"a": 1}'})
    job = _json_job(run)
    first = RobotNode(job)
    workdir = Path(str(first.start(pack(run, job.inputs), b"")["workdir"]))
    _poll_until_done(first, {})
    (workdir / "agents/agent-1/checkpoint").write_text("state")  # what the robot left
    # Execute: the same node ("" for a plain RobotNode) adopts; another node does not
    again = RobotNode(job)
    adopted = again.start(pack(run, job.inputs), b"", previous=("", str(workdir)))
    elsewhere = RobotNode(job)
    fresh = elsewhere.start(pack(run, job.inputs), b"", previous=("other-node", str(workdir)))
    try:
        _poll_until_done(again, {})
        _poll_until_done(elsewhere, {})
        # Assert
        assert adopted["adopted"] is True and adopted["workdir"] == str(workdir)
        assert (workdir / "agents/agent-1/checkpoint").read_text() == "state"
        assert fresh["adopted"] is False and fresh["workdir"] != str(workdir)
    finally:
        again.close()
        elsewhere.close()


def test_the_processes_backend_stops_a_jobs_helpers_once_it_has_exited(tmp_path: Path) -> None:
    _tree(tmp_path, {"configs/in.json": "[1]"})
    backend = ProcessBackend()
    try:
        started = backend.start(_json_job(tmp_path))
        for _ in range(300):  # bounded: 30 s
            if backend.poll([started]) != [None]:
                break
            time.sleep(0.1)
        helpers = [p for name, p in backend.group.procs if name.endswith("-helper")]
        # Assert: it ran in the run directory itself, and its helper has been stopped
        assert backend.poll([started]) == [0]
        assert json.loads((tmp_path / "agents/agent-1/out.json").read_text()) == [1]
        assert len(helpers) == 1 and helpers[0].poll() is not None
    finally:
        backend.stop_all()


def test_waiting_shows_the_fleets_progress_and_mirrors_each_job(tmp_path: Path) -> None:
    # Prepare: a job that writes its output and its progress file, mirrored elsewhere
    _tree(tmp_path, {"configs/in.json": '{"phase": "eval", "round": 0, "done": 2, "total": 2}'})
    job = _json_job(tmp_path)
    command = replace(
        job.command, args=("json.tool", "configs/in.json", "agents/agent-1/progress.json")
    )
    job = replace(job, command=command, mirrors=(("agents/agent-1", str(tmp_path / "copy")),))
    stream = io.StringIO()
    progress = FleetProgress(stream)
    progress.add("agent-1", tmp_path / "agents/agent-1", 2, 1, "x/agent-1", "x")
    backend = ProcessBackend()
    try:
        # Execute
        wait_all(backend, [backend.start(job)], progress)
    finally:
        backend.stop_all()
    # Assert: the robot's last progress, then its end; what it wrote is in the mirror
    assert stream.getvalue().splitlines() == ["[x/agent-1] eval 2/2", "[x] agent-1 finished"]
    assert json.loads((tmp_path / "copy" / "progress.json").read_text())["done"] == 2
    assert (tmp_path / "copy" / "client.log").exists()  # a directory's copy holds its logs


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--robot-cpus", "2"], "--robot-cpus needs --backend ray"),
        (["--ray-address", "10.0.0.1:6379"], "--ray-address needs --backend ray"),
        (["--backend", "ray", "--robot-cpus", "0"], "--robot-cpus must be > 0"),
        (["--backend", "ray", "--robot-restarts", "-1"], "--robot-restarts must be >= 0"),
        (["--backend", "ray", "--ray-address", "ray://head:10001"], "not a ray://"),
    ],
)
def test_backend_options_are_checked_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
) -> None:
    assert main(["--agents", "1", *options, "--out", str(tmp_path / "run")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_ray_backend_without_ray_says_how_to_install_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as if not installed
    monkeypatch.delitem(sys.modules, "fedsim.backends.ray_cluster", raising=False)
    assert main(["--agents", "1", "--backend", "ray", "--out", str(tmp_path / "run")]) == 2
    assert "pip install 'fedrl[ray]'" in capsys.readouterr().err


def test_batches_run_together_as_far_as_the_backend_has_room() -> None:
    # Prepare: `fedsim paper --seeds 2`: batches of 1+2 and 3 robots per seed
    from fedsim.launch import merge_batches
    from fedsim.specs import paper_specs

    batches = paper_specs({"episodes": 4, "round_every": 2}, 0, 2)
    sizes = [[s.agents for s in b] for b in batches]
    assert sizes == [[1, 2], [3], [1, 2], [3]]

    def merged(capacity: int | None) -> list[list[int]]:
        return [[s.agents for s in b] for b in merge_batches(batches, capacity)]

    # Execute / Assert: processes keep the batches; a cluster takes as many as fit at once
    assert merged(None) == sizes and merged(3) == sizes and merged(2) == sizes
    assert merged(6) == [[1, 2, 3], [1, 2, 3]]
    assert merged(12) == [[1, 2, 3, 1, 2, 3]]
