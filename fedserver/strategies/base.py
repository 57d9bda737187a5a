"""The strategy interface the federation server drives.

A strategy is pure aggregation math: it never sees gRPC, protobuf or torch. The server hands it
the current global weights and a batch of client updates (already validated: same names, shapes
and dtypes as the global model, all values finite) and gets the next global weights back.

Updates are *deltas* (client weights minus the global weights the client started from), so the
same code serves synchronous rounds (every delta has staleness 0) and asynchronous mixing (a
delta's staleness is how many versions the global model advanced since the client's base).

When the server calls ``aggregate`` is decided by two attributes:

* ``synchronous = True``: the server runs rounds; it calls ``aggregate`` once per round with all
  updates the round collected (every one with staleness 0).
* ``synchronous = False``: the server calls ``aggregate`` whenever ``buffer_size`` updates are
  waiting (FedAsync: 1, FedBuff: B); updates may have any staleness up to ``max_staleness``.

Failures are values, not exceptions: a strategy that cannot aggregate a batch (for example Krum
with too few updates) raises ``AggregationError`` with a message a person can act on; the server
then keeps the global model unchanged and reports the message.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.floating]
Weights = list[Array]


class AggregationError(ValueError):
    """A batch of updates cannot be aggregated by this strategy (the message says why)."""


@dataclass(frozen=True, kw_only=True)
class ClientUpdate:
    """One client's contribution, as the strategy sees it."""

    client_id: str
    """Stable identity of the client that sent it (for logs and per-client rules)."""
    weights: Weights
    """The client's full model after local training, one array per tensor (global order)."""
    delta: Weights
    """``weights`` minus the global weights at the client's base version."""
    num_samples: int
    """Local samples (environment steps) behind the update; used by sample-weighted rules."""
    staleness: int = 0
    """Global versions published since the client's base version (0 in synchronous rounds)."""


class Strategy(ABC):
    """Base class of all aggregation strategies (see the module docstring)."""

    name: ClassVar[str]
    synchronous: ClassVar[bool] = True
    buffer_size: int = 1
    max_staleness: int | None = 0

    @abstractmethod
    def aggregate(self, global_weights: Weights, updates: Sequence[ClientUpdate]) -> Weights:
        """Return the next global weights (new arrays; inputs are not modified)."""

    def stream_weights(self, num_samples: int, staleness: int) -> tuple[float, float] | None:
        """For a rule that is a weighted mean of the deltas, ``(c, t)``: the update's delta
        enters the running sum with coefficient ``c`` and the normaliser with ``t``
        (``fedserver.strategies.streaming``), and :meth:`apply` finishes the aggregate.
        None (the default): the rule needs the whole batch (``aggregate``)."""
        return None

    def apply(self, global_weights: Weights, pseudo_grad: Weights) -> Weights:
        """The next global weights from a mean streamed by the server (see
        :meth:`stream_weights`); state changes as in ``aggregate``."""
        raise NotImplementedError(f"strategy {self.name!r} does not stream")

    def accepts_staleness(self, staleness: int) -> bool:
        """Whether an update this many versions behind may be used at all."""
        return self.max_staleness is None or staleness <= self.max_staleness

    def state_dict(self) -> dict[str, Array]:
        """Server-side optimiser state to persist with each global version (default: none)."""
        return {}

    def state_identity(self) -> dict[str, str]:
        """What gives ``state_dict``'s arrays their meaning. The server stores it with the
        state and, after a restart, refuses state stored under another identity: keys alone
        do not tell Adam's second moment from Yogi's. Default: the strategy's name."""
        return {"strategy": self.name}

    def load_state_dict(self, state: dict[str, Array]) -> None:
        """Restore what ``state_dict`` returned, after a server restart (``ValueError`` for
        state this strategy does not keep)."""
        if state:
            raise ValueError(f"strategy {self.name!r} has no state, got keys {sorted(state)}")

    def client_config(self) -> dict[str, float]:
        """Values announced to clients at join (for example FedProx's ``mu``)."""
        return {}
