"""Per-round TensorBoard scalars of the server (``fedserver --tensorboard DIR``).

The coordinator already logs every round as structured events (``fedserver.logfmt``); the
:class:`RoundScalars` handler, attached to the ``fedserver`` logger, turns them into scalars
at step = the global version each round published (on a site server, ``fedserver --upstream``,
at step = the round, when it closes and its aggregate goes upstream):

* ``round/participants`` (updates aggregated), ``round/missed_clients``,
  ``round/aggregation_seconds``, ``round/failed_aggregations`` (batches the strategy could not
  aggregate since the previous round: nothing was published for them);
* ``round/update_norm_mean`` and ``round/update_norm_max`` (L2 norms of the updates' deltas),
  ``round/staleness_mean`` and ``round/staleness_max`` (versions behind, at aggregation);
* ``round/rejected_updates`` (uploads refused since the previous round: stale, invalid,
  duplicate, too large, corrupt, out of order) and ``round/rejected_requests`` (every refusal);
* ``clients/<metric>``: the mean of what the round's robots reported with their updates
  (``mean_return``, ``success_rate``, the learner's own figures).

``tensorboard`` is imported only when this is used (``fedrl.tensorboard``).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fedrl.tensorboard import ScalarWriter

UPDATE_REFUSALS = frozenset(
    {
        "InvalidUpdateError",
        "CorruptTransferError",
        "StaleUpdateError",
        "DuplicateUpdateError",
        "PayloadTooLargeError",
        "OutOfOrderError",
    }
)
"""The refusals that reject an uploaded update (the others refuse other calls too)."""


def round_figures(norms: Sequence[float], staleness: Sequence[float]) -> dict[str, float]:
    """A batch's update-delta L2 norms (as aggregated: after the norm bound) and staleness, mean
    and max of each: the coordinator logs them with its ``aggregated`` event."""
    if not norms:
        return {}
    return {
        "update_norm_mean": round(sum(norms) / len(norms), 6),
        "update_norm_max": round(max(norms), 6),
        "staleness_mean": round(sum(staleness) / len(staleness), 3),
        "staleness_max": float(max(staleness)),
    }


MAX_CLIENT_METRICS = 64
"""Distinct robot metric names a run writes to TensorBoard; later new names are not written."""


class RoundScalars(logging.Handler):
    """A logging handler writing the per-round scalars (see the module docstring)."""

    def __init__(self, logdir: Path) -> None:
        super().__init__(level=logging.INFO)
        self.writer = ScalarWriter(logdir)
        self._client_keys: set[str] = set()
        """The robots' metric names written so far: at most ``MAX_CLIENT_METRICS`` in a run
        (robots choose them; each new one is a new TensorBoard series)."""
        self._reset()

    def _reset(self) -> None:
        self.rejected_updates = 0
        self.rejected_requests = 0
        self.failed_aggregations = 0
        self.client_metrics: dict[str, list[float]] = defaultdict(list)

    def emit(self, record: logging.LogRecord) -> None:
        fields: dict[str, Any] = getattr(record, "fedrl_fields", {})
        event = record.getMessage()
        try:
            if event == "request_rejected":
                self.rejected_requests += 1
                self.rejected_updates += fields.get("error") in UPDATE_REFUSALS
            elif event == "update_accepted":
                for key, value in fields.items():
                    if key.startswith("m_") and isinstance(value, int | float):
                        name = key[2:]
                        if name not in self._client_keys:
                            if len(self._client_keys) >= MAX_CLIENT_METRICS:
                                continue
                            self._client_keys.add(name)
                        self.client_metrics[name].append(float(value))
            elif event == "aggregation_failed":
                self.failed_aggregations += 1
            elif event in ("aggregated", "site_round_closed"):  # (a site: fedserver.upstream)
                self._round(fields)
        except Exception:  # tracking must never take the server down
            self.handleError(record)

    def _round(self, fields: dict[str, Any]) -> None:
        missed = str(fields.get("missed", "-"))
        values: dict[str, float] = {
            "participants": fields.get("updates", 0),
            "missed_clients": 0 if missed == "-" else len(missed.split(",")),
            "aggregation_seconds": fields.get("seconds", 0.0),
            "failed_aggregations": self.failed_aggregations,
            "rejected_updates": self.rejected_updates,
            "rejected_requests": self.rejected_requests,
        }
        for key in ("update_norm_mean", "update_norm_max", "staleness_mean", "staleness_max"):
            if key in fields:
                values[key] = fields[key]
        step = int(fields["version"] if "version" in fields else fields["round"])
        self.writer.scalars(values, step, prefix="round/")
        means = {k: sum(v) / len(v) for k, v in self.client_metrics.items() if v}
        self.writer.scalars(means, step, prefix="clients/")
        self.writer.flush()
        self._reset()

    def close(self) -> None:
        self.writer.close()
        super().close()


def attach(logdir: Path, logger: logging.Logger | None = None) -> RoundScalars:
    """Start writing the server's per-round scalars into ``logdir`` (``ValueError`` without
    the tensorboard package); ``handler.close()`` and removing it from the logger stop it."""
    handler = RoundScalars(logdir)
    (logger or logging.getLogger("fedserver")).addHandler(handler)
    return handler
