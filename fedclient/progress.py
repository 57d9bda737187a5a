"""Progress of long training runs: a live line on a terminal, sparse log lines otherwise.

On a TTY (stderr) one line is rewritten in place after every episode; elsewhere (CI, a log
file, a process started by ``fedsim``) a plain ``key=value`` line is written every
``every`` episodes, so logs stay small and greppable.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import TextIO

from fedclient.learner.base import EpisodeRecord


class Progress:
    """Callback for a learner's ``train``: ``on_episode(record, records)``."""

    def __init__(
        self,
        label: str,
        total: int | None,
        *,
        every: int = 50,
        window: int = 20,
        stream: TextIO | None = None,
    ) -> None:
        self.label = label
        self.total = total
        self.every = every
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.recent: deque[EpisodeRecord] = deque(maxlen=window)
        self.done = 0
        self.started = time.monotonic()
        self.context = ""

    def on_episode(self, record: EpisodeRecord, _records: Sequence[EpisodeRecord]) -> None:
        self.recent.append(record)
        self.done += 1
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
        elif self.done % self.every == 0 or self.done == self.total:
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def line(self) -> str:
        n = len(self.recent)
        mean = sum(r.total_return for r in self.recent) / n if n else 0.0
        goals = sum(r.succeeded for r in self.recent)
        stats = self.recent[-1].stats if n else {}
        total = f"/{self.total}" if self.total else ""
        rate = self.done / max(time.monotonic() - self.started, 1e-9)
        parts = [
            f"[{self.label}]",
            self.context,
            f"episode={self.done}{total}",
            f"mean_return={mean:.3f}",
            f"success={goals / n if n else 0.0:.2f}",
            *(f"{key}={value:.3f}" for key, value in stats.items()),
            f"eps_per_s={rate:.1f}",
        ]
        return " ".join(p for p in parts if p)

    def close(self) -> None:
        if self.tty and self.done:
            self.stream.write("\n")
            self.stream.flush()
