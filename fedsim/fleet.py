"""The fleet's progress while fedsim runs it: one line per robot.

Each robot (``python -m fedsim.robot``) writes where it stands to ``progress.json`` in its
output directory (:class:`ProgressFile`, a ``fedclient`` progress observer: at most twice a
second, replaced atomically). fedsim reads them all (:class:`FleetProgress`) while it waits: on
a terminal one tqdm bar per robot updates in place; otherwise a plain line is printed for a
robot when it starts a round or a phase and every tenth of its work, so logs stay short.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from fedclient.progress import ProgressUpdate

PROGRESS_FILE = "progress.json"
WRITE_EVERY = 0.5
"""Seconds between two writes of a robot's progress file (the last episode is always written)."""


class ProgressFile:
    """A progress observer writing the latest :class:`ProgressUpdate` to ``path`` as JSON."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._written = 0.0

    def __call__(self, update: ProgressUpdate) -> None:
        now = time.monotonic()
        last = update.total is not None and update.done >= update.total
        if now - self._written < WRITE_EVERY and not last:
            return
        self._written = now
        data = {
            "phase": update.phase,
            "round": update.round,
            "done": update.done,
            "total": update.total,
            "unit": update.unit,
            "figures": {k: v for k, v in update.figures.items() if k in ("mean_return", "success")},
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        temp = self.path.with_name(f".{self.path.name}.tmp")
        temp.write_text(json.dumps(data))
        os.replace(temp, self.path)  # a reader never sees half a file


@dataclass
class _Robot:
    label: str
    path: Path
    episodes: int
    """Training episodes in the whole run."""
    round_every: int
    bar: Any = None
    seen: float = 0.0
    """The progress file's modification time last read."""
    printed: tuple[str, int, int] = ("", -1, -1)
    """(phase, round, done) last printed (plain lines)."""


class FleetProgress:
    """The progress of the robots given to :meth:`add`, shown on ``stream``."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if callable(isatty) else False
        self.robots: dict[tuple[str, str], _Robot] = {}

    def add(
        self, name: str, out: Path, episodes: int, round_every: int, label: str, group: str = ""
    ) -> None:
        """Follow robot ``name`` of configuration ``group`` (robots of two configurations
        may share a name), whose output directory is ``out``, shown as ``label``."""
        robot = _Robot(label, out / PROGRESS_FILE, episodes, round_every)
        if self.tty:
            from tqdm import tqdm

            robot.bar = tqdm(
                total=episodes, desc=label, unit="ep", position=len(self.robots),
                file=self.stream, leave=True, dynamic_ncols=True,
            )  # fmt: skip
        self.robots[group, name] = robot

    def poll(self) -> None:
        """Read every progress file that changed and show it."""
        for robot in self.robots.values():
            try:
                mtime = robot.path.stat().st_mtime
                if mtime == robot.seen:
                    continue
                data = json.loads(robot.path.read_text())
            except (OSError, ValueError):  # not written yet, or replaced while read
                continue
            robot.seen = mtime
            self._show(robot, data)

    def _show(self, robot: _Robot, data: dict[str, Any]) -> None:
        phase, round_, done = str(data["phase"]), int(data["round"]), int(data["done"])
        total = int(data["total"] or robot.episodes)
        if phase == "train" and round_:
            done, total = (round_ - 1) * robot.round_every + done, robot.episodes
        figures = " ".join(f"{k}={v:.2f}" for k, v in data.get("figures", {}).items())
        where = f"round {round_} " if round_ else ""
        if robot.bar is not None:
            robot.bar.set_description_str(f"{robot.label} {phase}", refresh=False)
            robot.bar.total = total
            robot.bar.n = done
            robot.bar.set_postfix_str(f"{where}{figures}".strip(), refresh=False)
            robot.bar.refresh()
            return
        last_phase, last_round, last_done = robot.printed
        if (phase, round_) == (last_phase, last_round) and done - last_done < max(1, total // 10):
            return
        robot.printed = (phase, round_, done)
        line = f"[{robot.label}] {phase} {where}{done}/{total} {figures}".rstrip()
        print(line, file=self.stream, flush=True)

    def finished(self, name: str, group: str) -> None:
        """Robot ``name`` of configuration ``group`` has exited successfully (a robot not
        followed, or followed without a bar: a plain ``[group] name finished`` line)."""
        self.poll()
        robot = self.robots.get((group, name))
        if robot is not None and robot.bar is not None:
            robot.bar.set_description_str(f"{robot.label} done")
            robot.bar.refresh()
        else:
            print(f"[{group}] {name} finished", file=self.stream, flush=True)

    def close(self) -> None:
        for robot in self.robots.values():
            if robot.bar is not None:
                robot.bar.close()
                robot.bar = None
