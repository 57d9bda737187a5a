"""The federated loop stopped and started again: SIGTERM in the middle of a round's training, a
completed run run again, a crash between an update's file and its checkpoint, damaged files,
and a refused version that holds the robot's own update."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from live_server import CountingInterceptor, second_face

from fedclient.config import RobotConfig, load_robot_config, parse_robot_config
from fedclient.envs import make_env
from fedclient.federated import FederatedRun, run_federated
from fedclient.hooks import Hooks
from fedclient.learner import make_learner
from fedclient.learner.base import Weights
from fedclient.learner.ddqn import DQNConfig, DQNLearner
from fedclient.model_io import load_model, save_model
from fedclient.run_state import DamagedCheckpoint, RunState, restore_run, save_run

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
UPLOADS = ("UploadUpdate", "Exchange", "ExchangeSmall")


def _robot_file(tmp_path: Path, address: str, token_file: Path, **server: float) -> Path:
    """A robot file ``robot.toml`` (robot "r", output ``out``): 4 episodes a round, progress
    logged after every episode."""
    extra = "".join(f"{key} = {value}\n" for key, value in server.items())
    path = tmp_path / "robot.toml"
    path.write_text(
        f'[robot]\nid = "r"\nseed = 1\nout = "out"\n'
        f'[server]\naddress = "{address}"\ntoken_file = "{token_file}"\n'
        f"retry_max_elapsed = 10.0\n{extra}"
        "[train]\nepisodes_per_round = 4\neval_episodes = 2\nmax_episode_steps = 20\n"
        "progress_every = 1\n"
        "[learner]\nseed = 1\nburn_in = 32\n"
    )
    return path


def _initial_model(cfg: RobotConfig) -> Weights:
    """The robot's learner's initial network (what ``fedclient init-model`` writes)."""
    env = make_env(cfg)
    try:
        return make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        ).get_weights()
    finally:
        env.close()


def _start(tmp_path: Path, log: Path, *command: str) -> subprocess.Popen[str]:
    with log.open("w") as err:
        return subprocess.Popen(
            [sys.executable, "-m", *command],
            cwd=tmp_path,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )


async def _until(done: Callable[[], bool], what: str, timeout: float) -> None:
    for _ in range(int(timeout * 10)):
        if done():
            return
        await asyncio.sleep(0.1)
    raise AssertionError(f"timed out ({timeout:.0f} s) waiting for {what}")


async def _exit_status(proc: subprocess.Popen[str], timeout: float) -> int:
    """The process's exit status, awaited without blocking the in-process server."""
    await _until(lambda: proc.poll() is not None, "the robot to exit", timeout)
    return proc.returncode


def _kill(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _tail(log: Path) -> str:
    return log.read_text()[-3000:]


@pytest.mark.slow
async def test_sigterm_mid_training_then_a_restart_trains_that_round_again_and_uploads(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: a synchronous 2-round run waiting for its one robot (min_clients = the fleet),
    # the robot a straggler (0.5 s per episode) so that SIGTERM lands mid-round
    async with server_factory(rounds=2, min_clients=1) as srv:
        config = _robot_file(tmp_path, srv.target, srv.token_file("r"))
        await srv.publish_initial(_initial_model(load_robot_config(config)))
        first_log, second_log = tmp_path / "first.log", tmp_path / "second.log"
        first = _start(
            tmp_path, first_log, "fedsim.robot", "run", "--config", "robot.toml",
            "--episode-delay", "0.5",
        )  # fmt: skip
        try:
            # Execute: SIGTERM after the first episode of round 2 (on version 1)...
            await _until(
                lambda: "round=2 base=v1 episode=1/4" in first_log.read_text(), "round 2", 120
            )
            first.send_signal(signal.SIGTERM)
            interrupted = await _exit_status(first, 60)
        finally:
            _kill(first)
        state = json.loads((tmp_path / "out" / "checkpoint" / "run.json").read_text())["state"]
        # ...then the robot starts again, as `fedclient run`
        second = _start(tmp_path, second_log, "fedclient.cli", "run", "--config", "robot.toml")
        try:
            await _until(lambda: srv.coordinator.status().global_version == 2, "v2", 90)
            restarted = await _exit_status(second, 90)
        finally:
            _kill(second)
        rows = srv.store._db.execute(
            "SELECT base_version, applied_version FROM updates WHERE client_id = 'r'"
        ).fetchall()
    # Assert: the interrupted round was not recorded (the checkpoint is round 1's, its update
    # settled), and the restarted robot trained on version 1 and uploaded: round 2 closed on
    # its update and the run completed
    assert interrupted == 143, _tail(first_log)
    assert (state["round"], state["held_version"], state["pending"]) == (1, 0, None)
    assert restarted == 0, _tail(second_log)
    assert sorted(rows) == [(0, 1), (1, 2)]
    assert "round 2 interrupted after" in first_log.read_text()


@pytest.mark.slow
async def test_running_a_completed_run_again_evaluates_its_final_model_without_the_server(
    tmp_path: Path, server_factory: Any
) -> None:
    # Prepare: a 1-round run, completed by the robot's loop (then, say, SIGKILL during the
    # final evaluation, or a service manager restarting it)
    async with server_factory(rounds=1, min_clients=1) as srv:
        config = _robot_file(tmp_path, srv.target, srv.token_file("r"))
        cfg = load_robot_config(config)
        await srv.publish_initial(_initial_model(cfg))
        await asyncio.to_thread(run_federated, cfg, cfg.out_dir, 2)
        final = load_model(tmp_path / "out" / "model.npz")
        state = json.loads((tmp_path / "out" / "checkpoint" / "run.json").read_text())["state"]
        (tmp_path / "out" / "eval.jsonl").unlink()  # (the evaluation that was cut short)
        log = tmp_path / "again.log"
        # Execute: `fedclient run` again on the same output directory
        again = _start(tmp_path, log, "fedclient.cli", "run", "--config", "robot.toml")
        try:
            status = await _exit_status(again, 90)
        finally:
            _kill(again)
        stdout = again.communicate()[0]
        registered = srv.coordinator.status("r").registered
    # Assert: the run again exited 0 with a fresh evaluation of the same final model and
    # never joined the server; the checkpoint says complete and names no update
    assert status == 0, _tail(log)
    assert "already complete" in log.read_text() and "Traceback" not in log.read_text()
    summary = json.loads((tmp_path / "out" / "eval_summary.json").read_text())
    assert float(stdout.splitlines()[-1]) == round(summary["mean_return"], 6)
    assert len((tmp_path / "out" / "eval.jsonl").read_text().splitlines()) == 2
    for name, array in load_model(tmp_path / "out" / "model.npz").items():
        np.testing.assert_array_equal(final[name], array)
    assert not registered
    assert state["final_version"] == 1 and state["pending"] is None
    assert not list((tmp_path / "out").glob("pending_update*.npz"))


def _offline_robot(tmp_path: Path) -> RobotConfig:
    return parse_robot_config(
        {
            "robot": {"id": "a", "seed": 1, "out": str(tmp_path / "a")},
            "train": {"episodes_per_round": 1, "max_episode_steps": 20},
            "learner": {"burn_in": 32},
        }
    )


def test_a_crash_before_a_new_updates_checkpoint_keeps_the_old_update_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: round 1 trained and checkpointed (its update pending)
    cfg = _offline_robot(tmp_path)
    env: Any = make_env(cfg)
    try:
        run = FederatedRun(cfg, tmp_path / "a", env)
        base = run.learner.get_weights()
        run._train_round(0, base, 0.0)
        assert run.state.pending is not None
        old = run.state.pending
        sent = load_model(tmp_path / "a" / old.file)

        # Execute: round 2's update is written, then the robot dies before its checkpoint
        # commits (SIGKILL, power cut: the commit never happens)
        def die(*_: object) -> None:
            raise SystemExit("killed")

        monkeypatch.setattr("fedclient.federated.save_run", die)
        with pytest.raises(SystemExit):
            run._train_round(1, {k: v + np.float32(1.0) for k, v in base.items()}, 0.0)
        monkeypatch.undo()
        resumed = FederatedRun(cfg, tmp_path / "a", env)
    finally:
        env.close()
    # Assert: the restart re-sends the old update, id and base with their own weights; the
    # unnamed new file is gone
    assert resumed.state.pending == old
    again = load_model(tmp_path / "a" / old.file)
    for name, array in sent.items():
        np.testing.assert_array_equal(again[name], array)
    assert [p.name for p in (tmp_path / "a").glob("pending_update*.npz")] == [old.file]


def test_a_cut_short_model_file_is_a_value_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "model.npz"
    save_model(path, {"w": np.arange(1000, dtype=np.float32)})
    path.write_bytes(path.read_bytes()[:1500])
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: cannot read model .*again"):
        load_model(path)


def _checkpointed_learner(directory: Path) -> DQNLearner:
    from gymnasium import spaces

    learner = DQNLearner(
        spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32),
        spaces.Discrete(2),
        DQNConfig(hidden_sizes=(8,), batch_size=4, burn_in=4, buffer_size=16),
    )
    save_run(directory, learner, RunState(held_version=2, round=3))
    return learner


def _cut_in_half(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize("damaged", ["run.json", "networks", "replay"])
def test_a_damaged_checkpoint_is_an_error_naming_the_file_and_what_to_do(
    tmp_path: Path, damaged: str
) -> None:
    learner = _checkpointed_learner(tmp_path)
    if damaged == "run.json":
        _cut_in_half(tmp_path / "run.json")
        named = tmp_path / "run.json"
    else:  # a file of the learner's own (torch's networks, numpy's replay buffer)
        (saved,) = tmp_path.glob(f"learner-*/{damaged}-*")
        _cut_in_half(saved)
        named = saved.parent
    with pytest.raises(DamagedCheckpoint) as caught:
        restore_run(tmp_path, learner)
    message = str(caught.value)
    assert message.startswith(f"{named}: the robot's checkpoint is damaged")
    assert f"move {tmp_path} away to start this robot afresh" in message


@pytest.mark.parametrize("damaged", ["run.json", "learner", "update"])
async def test_fedclient_run_on_damaged_files_exits_2_naming_the_file_and_what_to_do(
    tmp_path: Path, server_factory: Any, damaged: str
) -> None:
    # Prepare: a robot's output directory after round 1's training (its checkpoint and its
    # update, still to send), then one of its files cut in half
    async with server_factory(rounds=1, min_clients=1) as srv:
        config = _robot_file(tmp_path, srv.target, srv.token_file("r"))
        cfg = load_robot_config(config)
        env: Any = make_env(cfg)
        try:
            run = FederatedRun(cfg, cfg.out_dir, env)
            await srv.publish_initial(run.learner.get_weights())
            run._train_round(0, run.learner.get_weights(), 0.0)
        finally:
            env.close()
        assert run.state.pending is not None
        ckpt = cfg.out_dir / "checkpoint"
        cut = {
            "run.json": ckpt / "run.json",
            "learner": next(ckpt.glob("learner-*/networks-*.pt")),  # (torch's file)
            "update": cfg.out_dir / run.state.pending.file,  # (read to send it, after join)
        }[damaged]
        _cut_in_half(cut)
        log = tmp_path / "run.log"
        # Execute
        proc = _start(tmp_path, log, "fedclient.cli", "run", "--config", "robot.toml")
        try:
            status = await _exit_status(proc, 90)
        finally:
            _kill(proc)
    # Assert: the usual exit status and one-line error, naming the file (the learner's
    # directory for a learner file) and what to do, and no traceback
    err = log.read_text()
    assert status == 2, err[-3000:]
    assert "Traceback" not in err
    error = err.strip().splitlines()[-1]
    assert error.startswith("fedclient: error: "), error
    named = cut if damaged != "learner" else cut.parent
    assert str(named.relative_to(tmp_path)) in error  # (paths as given: robot.toml's "out")
    assert f"move {ckpt.relative_to(tmp_path)} away" in error


@pytest.mark.parametrize(("strategy", "resends"), [("fedavg", 0), ("fedasync", 1)])
async def test_a_refused_version_holding_the_robots_update_is_not_answered_with_resends(
    tmp_path: Path, server_factory: Any, strategy: str, resends: int
) -> None:
    # Prepare: a run whose one robot's upload makes version 1 (it closes the synchronous
    # round; FedAsync applies each update); the update is poisoned (1e30 weights: non-finite
    # Q-values), so the robot's model check refuses version 1; status polls every 0.2 s
    poisoned = Hooks(
        transform_update=lambda trained, _: {k: np.full_like(v, 1e30) for k, v in trained.items()}
    )
    async with server_factory(rounds=3, min_clients=1, norm_bound=0, strategy=strategy) as srv:
        counting = CountingInterceptor()
        async with second_face(srv, counting) as target:
            cfg = load_robot_config(
                _robot_file(tmp_path, target, srv.token_file("r"), status_poll=0.2)
            )
            env: Any = make_env(cfg)
            try:
                run = FederatedRun(cfg, cfg.out_dir, env, poisoned)
                await srv.publish_initial(run.learner.get_weights())
                task = asyncio.create_task(run.run())
                try:
                    await _until(lambda: run.state.held_version == 1, "v1 to be refused", 60)
                    # Execute: the robot waits for version 2 (which nobody trains) for 3 s
                    await asyncio.sleep(3.0)
                    uploads = sum(counting.calls[m] for m in UPLOADS)
                finally:
                    task.cancel()
                    with pytest.raises(asyncio.CancelledError):
                        await task
            finally:
                env.close()
        status = srv.coordinator.status()
    state = json.loads((cfg.out_dir / "checkpoint" / "run.json").read_text())["state"]
    # Assert: version 1's upload and, while the robot waits, no resend of it (an
    # asynchronous server's answer cannot say the update went into version 1: one resend,
    # answered "already accepted", tells it); the checkpoint no longer names the update,
    # nor is its file kept
    assert status.global_version == 1
    assert uploads == 1 + resends, counting.order
    assert state["pending"] is None and not list(cfg.out_dir.glob("pending_update*.npz"))
