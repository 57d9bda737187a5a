"""TensorBoard scalars, for the robots and the server alike (``--tensorboard DIR``).

:class:`ScalarWriter` writes TensorBoard event files with the ``tensorboard`` package's own
writer, so neither side needs torch or TensorFlow; ``tensorboard`` itself is imported only
when a writer is made (``pip install 'fedrl[tensorboard]'``; without it, a ``ValueError``
names that extra). One directory is one TensorBoard run: ``tensorboard --logdir PARENT``
shows every run below ``PARENT`` (fedsim puts a fleet's robots and server side by side).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

EXTRA_HINT = "pip install 'fedrl[tensorboard]'"


class ScalarWriter:
    """Scalars into a TensorBoard event file in ``logdir`` (created if missing).

    ``purge_step``: a run resumed from a checkpoint; TensorBoard then drops whatever an earlier
    life of the run logged at that step or later (torch's
    ``SummaryWriter(purge_step=...)`` does the same), so a crash does not leave a doubled curve.
    """

    def __init__(self, logdir: Path, *, purge_step: int | None = None) -> None:
        try:
            from tensorboard.compat.proto import event_pb2, summary_pb2
            from tensorboard.summary.writer.event_file_writer import EventFileWriter
        except ImportError as exc:
            raise ValueError(
                f"--tensorboard needs the tensorboard package ({exc}): {EXTRA_HINT}"
            ) from exc
        logdir.mkdir(parents=True, exist_ok=True)
        self.logdir = logdir
        self._event, self._summary = event_pb2, summary_pb2
        self._writer: Any = EventFileWriter(str(logdir), flush_secs=10)
        if purge_step is not None:
            start = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
            self._writer.add_event(
                event_pb2.Event(wall_time=time.time(), step=purge_step, session_log=start)
            )

    def scalar(self, tag: str, value: float, step: int) -> None:
        """Log ``value`` as ``tag`` at ``step`` (a non-finite value is skipped)."""
        self.scalars({tag: value}, step)

    def scalars(self, values: Mapping[str, float], step: int, *, prefix: str = "") -> None:
        """Log every ``tag: value`` (as ``prefix + tag``) at ``step`` in one event."""
        summary = self._summary.Summary(
            value=[
                self._summary.Summary.Value(tag=prefix + tag, simple_value=float(value))
                for tag, value in values.items()
                if isinstance(value, int | float) and math.isfinite(value)
            ]
        )
        if summary.value:
            event = self._event.Event(wall_time=time.time(), step=int(step), summary=summary)
            self._writer.add_event(event)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        """Flush and close the file; safe to call twice."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> ScalarWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
