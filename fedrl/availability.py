"""The availability a robot reports in its capabilities, as both sides read it.

A server that samples (``fedserver.sampling``) draws only robots that are available, and a
robot that knows it is not (its capabilities file says so, ``fedclient.availability``) does
not train in a round that drew it before its report got there. The keys:

* ``available``: ``"false"`` (or ``"no"``, ``"0"``) takes the robot out of sampling;
* ``docked``: ``"true"`` (or ``"yes"``, ``"1"``) does the same (a robot on its charger);
* ``battery``: the state of charge as a fraction in [0, 1] (``"0.15"``); below the server's
  ``min_battery`` the robot is not sampled.

A missing key means "available". A value that is none of these means nothing, and raises.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

AVAILABLE_KEY = "available"
DOCKED_KEY = "docked"
BATTERY_KEY = "battery"
_TRUE = ("true", "yes", "1")
_FALSE = ("false", "no", "0")


def _flag(key: str, value: str) -> bool:
    text = value.strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise ValueError(f"capability {key!r} must be true or false, got {value[:40]!r}")


def unavailable_reason(capabilities: Mapping[str, str], min_battery: float) -> str | None:
    """Why a robot reporting ``capabilities`` may not be sampled (None: it may). Raises
    ``ValueError`` for a value of one of the keys above that means nothing."""
    if AVAILABLE_KEY in capabilities and not _flag(AVAILABLE_KEY, capabilities[AVAILABLE_KEY]):
        return "available=false"
    if DOCKED_KEY in capabilities and _flag(DOCKED_KEY, capabilities[DOCKED_KEY]):
        return "docked"
    if BATTERY_KEY in capabilities:
        raw = capabilities[BATTERY_KEY]
        try:
            level = float(raw)
        except ValueError:
            level = math.nan
        if not (math.isfinite(level) and 0 <= level <= 1):
            raise ValueError(
                f"capability {BATTERY_KEY!r} is the state of charge as a fraction in [0, 1] "
                f"(e.g. 0.85), got {raw[:40]!r}"
            )
        if level < min_battery:
            return f"battery {level:g} < min_battery {min_battery:g}"
    return None
