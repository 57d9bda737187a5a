"""How an episode ended, and what counts as a success: one definition for the robot's logs,
the metrics it sends with each update and fedsim's reports.

An environment may say how an episode ended in ``info["outcome"]`` (the navigation task: "goal",
"collision", "timeout") and/or in Gymnasium's conventional ``info["is_success"]``. An episode
that ended without an outcome was cut short by a limit: a timeout.
"""

from __future__ import annotations

from collections.abc import Iterable

GOAL, COLLISION, TIMEOUT = "goal", "collision", "timeout"
OUTCOMES = (GOAL, COLLISION, TIMEOUT)
"""The outcomes reports count, in the order they list them."""


def outcome_of(outcome: str | None) -> str:
    """The outcome to log for an episode whose environment reported ``outcome``."""
    return outcome or TIMEOUT


def succeeded(outcome: str | None, is_success: bool | None = None) -> bool:
    """Whether an episode succeeded: its outcome is the goal or its ``is_success`` is true."""
    return outcome == GOAL or is_success is True


def rate(flags: Iterable[bool]) -> float:
    """The fraction of true values (0.0 for none at all)."""
    values = list(flags)
    return sum(values) / len(values) if values else 0.0
