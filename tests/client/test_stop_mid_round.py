"""A robot that is stopping (SIGTERM, Ctrl-C) in the middle of a round's training stops
driving at its next step, not at the end of its episode, and logs nothing of the round."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import time
from pathlib import Path
from typing import Any

from bridges import RobotState
from fedclient.config import parse_robot_config
from fedclient.federated import FederatedRun
from fedclient.task import NavigationEnv, TimeLimit

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridges"))
from kinematic import KinematicBridge

PERIOD = 0.05


class _TimedBridge(KinematicBridge):
    """A base whose step takes its control period, as a real one does; records each."""

    def __init__(self) -> None:
        super().__init__(period=PERIOD)
        self.steps: list[tuple[float, float, float]] = []
        """(time, linear, angular) of every command: the steps' and the halts' zeros."""

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        time.sleep(self.period)
        self.steps.append((time.monotonic(), linear, angular))
        return super()._step(linear, angular, timeout)

    def _halt(self) -> None:
        self.steps.append((time.monotonic(), 0.0, 0.0))
        super()._halt()


class _Running:
    """The server's side as the round's watcher sees it: the run goes on."""

    async def status(self) -> Any:
        class Status:
            state = "running"
            global_version = 0

        return Status()


def test_a_robot_stopping_mid_episode_stops_driving_at_its_next_step(tmp_path: Path) -> None:
    # Prepare: episodes of up to 200 steps of 50 ms each (10 s) in a large arena
    cfg = parse_robot_config(
        {
            "robot": {"id": "r", "out": str(tmp_path)},
            "train": {"episodes_per_round": 5, "max_episode_steps": 200},
            "learner": {"burn_in": 100_000},
            "task": {"control_period": PERIOD, "arena_size": 40.0, "min_target_distance": 15.0},
        }
    )
    bridge = _TimedBridge()
    env = TimeLimit(NavigationEnv(bridge, cfg.task, owns_bridge=True), 200)
    run = FederatedRun(cfg, tmp_path, env)
    stopped_at = 0.0

    async def train_then_stop() -> None:
        nonlocal stopped_at
        training = asyncio.create_task(
            run._train_watched(_Running(), 0, run.learner.get_weights(), 0.0)  # type: ignore[arg-type]
        )
        try:  # mid-episode: 10 of its 200 steps (counted: the thread may be slow to start)
            deadline = time.monotonic() + 30
            while len(bridge.steps) < 10 and not training.done():
                assert time.monotonic() < deadline, "the robot never drove"
                await asyncio.sleep(0.01)
        finally:
            stopped_at = time.monotonic()
            training.cancel()  # what SIGTERM's exception or Ctrl-C does to the round
            with contextlib.suppress(asyncio.CancelledError):
                await training

    # Execute (asyncio.run waits for the training thread before it returns)
    try:
        asyncio.run(train_then_stop())
        steps_before = [s for s in bridge.steps if s[0] <= stopped_at]
        after = [s for s in bridge.steps if s[0] > stopped_at]
    finally:
        env.close()
    # Assert: at most the step in progress ran after the stop, then the base got zero (from
    # the training thread, not only at close); the round is not done, and none of its
    # episodes is in train.jsonl (a restart trains it again)
    moving = [s for s in after if s[1:] != (0.0, 0.0)]
    assert len(steps_before) >= 10
    assert len(moving) <= 1
    assert after and after[-1][1:] == (0.0, 0.0) and len(after) <= 2
    assert run.state.round == 0
    log = tmp_path / "train.jsonl"
    assert not log.exists() or log.read_text().strip() == ""
