"""fedsim's fleet progress: each robot's progress file, shown as one tqdm bar per robot on a
terminal and as sparse plain lines otherwise."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

from fedclient.progress import ProgressUpdate
from fedsim.fleet import PROGRESS_FILE, FleetProgress, ProgressFile


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _update(done: int, round_: int, phase: str = "train", total: int = 10) -> ProgressUpdate:
    return ProgressUpdate(
        label="r", phase=phase, done=done, total=total, round=round_,
        figures={"mean_return": 1.5, "success": 0.25, "epsilon": 0.3},
    )  # fmt: skip


def test_the_progress_file_is_throttled_but_always_holds_the_last_episode(tmp_path: Path) -> None:
    path = tmp_path / "a" / PROGRESS_FILE
    observer = ProgressFile(path)
    observer(_update(1, 1))
    observer(_update(2, 1))  # within WRITE_EVERY of the first: not written
    assert json.loads(path.read_text())["done"] == 1
    observer(_update(10, 1))  # the last episode of the work: always written
    data = json.loads(path.read_text())
    assert (data["done"], data["round"], data["phase"]) == (10, 1, "train")
    assert data["figures"] == {"mean_return": 1.5, "success": 0.25}  # the learner's are left out


def _fleet(tmp_path: Path, stream: Any) -> tuple[FleetProgress, dict[str, ProgressFile]]:
    fleet = FleetProgress(stream)
    files = {}
    for name in ("agent-1", "agent-2"):
        fleet.add(name, tmp_path / name, episodes=40, round_every=10, label=f"g/{name}", group="g")
        files[name] = ProgressFile(tmp_path / name / PROGRESS_FILE)
    return fleet, files


def test_off_a_terminal_each_robot_prints_a_line_per_round_and_phase(tmp_path: Path) -> None:
    stream = io.StringIO()
    fleet, files = _fleet(tmp_path, stream)
    fleet.poll()  # nothing written yet: nothing shown
    files["agent-1"](_update(10, 2))  # round 2 done: 20 of the run's 40 episodes
    fleet.poll()
    fleet.poll()  # unchanged file: no second line
    files["agent-2"](_update(3, 0, phase="eval", total=3))
    fleet.finished("agent-2", "g")
    lines = stream.getvalue().splitlines()
    assert lines == [
        "[g/agent-1] train round 2 20/40 mean_return=1.50 success=0.25",
        "[g/agent-2] eval 3/3 mean_return=1.50 success=0.25",
        "[g] agent-2 finished",
    ]


def test_on_a_terminal_each_robot_is_one_bar_updated_in_place(tmp_path: Path) -> None:
    stream: Any = _Terminal()
    fleet, files = _fleet(tmp_path, stream)
    files["agent-1"](_update(10, 3))
    files["agent-2"](_update(10, 1))
    fleet.poll()
    fleet.finished("agent-1", "g")
    fleet.close()
    text = stream.getvalue()
    assert "g/agent-1 done" in text and "30/40" in text  # round 3 of 4 done
    assert "g/agent-2 train" in text and "10/40" in text and "round 1" in text
    assert "\r" in text and "finished" not in text  # bars, not plain lines
