"""Progress of long work (training, evaluation): a tqdm bar on a terminal, log lines otherwise.

On a terminal (stderr is a TTY) a tqdm bar updates in place, with the recent mean return and
success rate and the learner's latest figures after it. Elsewhere (CI, a log file, a process
started by ``fedsim``) a plain ``key=value`` line is written every ``every`` episodes and at
the end, so logs stay small and greppable. An ``observer`` (``fedclient.hooks.Hooks``'s
``progress``) also gets a :class:`ProgressUpdate` after every episode: ``fedsim`` shows its
fleet from these.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

from fedclient.learner.base import EpisodeRecord


@dataclass(frozen=True, kw_only=True)
class ProgressUpdate:
    """Where a piece of work stands, after one more episode."""

    label: str
    """Whose work (the robot's id)."""
    phase: str
    """``train`` or ``eval``."""
    done: int
    """Episodes (or, with ``unit = "step"``, steps) done."""
    total: int | None
    """Episodes (steps) to do; None when only a step budget bounds them."""
    unit: str = "episode"
    round: int = 0
    """The federation round being trained (0: not federated)."""
    figures: Mapping[str, float] = field(default_factory=dict)
    """The recent mean return and success rate, and the learner's latest figures."""


ProgressObserver = Callable[[ProgressUpdate], None]


class Progress:
    """Callback for a learner's ``train`` or ``evaluate``: ``on_episode(record, records)``."""

    def __init__(
        self,
        label: str,
        total: int | None,
        *,
        every: int = 50,
        window: int = 20,
        stream: TextIO | None = None,
        phase: str = "train",
        unit: str = "episode",
        round_: int = 0,
        context: str = "",
        observer: ProgressObserver | None = None,
    ) -> None:
        self.label, self.total, self.every = label, total, every
        self.phase, self.unit, self.round, self.observer = phase, unit, round_, observer
        self.stream = stream if stream is not None else sys.stderr
        self.tty = _isatty(self.stream)
        self.recent: deque[EpisodeRecord] = deque(maxlen=window)
        self.done = 0
        self.episodes = 0
        self.started = time.monotonic()
        self.context = context
        self._bar: Any = None
        if self.tty:
            from tqdm import tqdm

            desc = " ".join(
                p for p in (label, phase if phase != "train" else "", self.context) if p
            )
            self._bar = tqdm(
                total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True, leave=True
            )

    def on_episode(self, record: EpisodeRecord, _records: Sequence[EpisodeRecord]) -> None:
        self.recent.append(record)
        self.episodes += 1
        step = record.steps if self.unit == "step" else 1
        self.done += step
        if self._bar is not None:
            self._bar.set_postfix_str(self._postfix(), refresh=False)
            self._bar.update(step)
        elif self.episodes % self.every == 0 or (self.total and self.done >= self.total):
            self.stream.write(self.line() + "\n")
            self.stream.flush()
        if self.observer is not None:
            self.observer(
                ProgressUpdate(
                    label=self.label,
                    phase=self.phase,
                    done=self.done,
                    total=self.total,
                    unit=self.unit,
                    round=self.round,
                    figures=self.figures(),
                )
            )

    def figures(self) -> dict[str, float]:
        """Mean return and success over the recent episodes, the learner's latest figures."""
        n = len(self.recent)
        stats = dict(self.recent[-1].stats) if n else {}
        return {
            "mean_return": sum(r.total_return for r in self.recent) / n if n else 0.0,
            "success": sum(r.succeeded for r in self.recent) / n if n else 0.0,
            **stats,
        }

    def _postfix(self) -> str:
        return " ".join(f"{key}={value:.3g}" for key, value in self.figures().items())

    def line(self) -> str:
        total = f"/{self.total}" if self.total else ""
        rate = self.episodes / max(time.monotonic() - self.started, 1e-9)
        parts = [
            f"[{self.label}]",
            self.phase if self.phase != "train" else "",
            self.context,
            f"{self.unit}={self.done}{total}",
            *(f"{key}={value:.3f}" for key, value in self.figures().items()),
            f"eps_per_s={rate:.1f}",
        ]
        return " ".join(p for p in parts if p)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _isatty(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty()) if callable(isatty) else False
