"""What a robot tells the server about its own state: the ``[server] capabilities_file``.

A server that samples its robots (``fedserver --sample``) picks only robots that are available,
and a robot says whether it is through the capabilities it reports at Join: ``docked``,
``available`` and ``battery`` (see ``fedserver.sampling``). The robot's software rarely knows
these facts itself (a dock, a battery monitor or an operator does), so the federated loop reads
them from a small TOML file that whatever knows writes, for example::

    docked = true
    battery = 0.15      # state of charge, a fraction in [0, 1]

The loop re-reads the file before each round and every second while it waits for the
server, and joins the server again when what it says changed (at most once per
:data:`REPORT_INTERVAL` seconds, under the server's per-robot join limit). A sampled round
that draws the robot while the file says it is docked or not available (the server drew it
on what it had reported) is not trained: the robot reports the change as soon as it may, and
the server gives its place to another robot. Write the file atomically (a temporary file
renamed over it); a file that cannot be parsed is logged and the values reported last stay
in force. A missing file reports nothing (the robot counts as available).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

REPORT_INTERVAL = 10.0
"""Least seconds between two reports (joins) of changed values."""


def read_capabilities(path: Path) -> dict[str, str]:
    """The file's entries as capability strings (``true`` -> ``"true"``, ``0.15`` ->
    ``"0.15"``); ``{}`` if it does not exist. Raises ``ValueError`` (naming the file) for
    invalid TOML or a value that is not a string, boolean or finite number."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read it: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from exc
    out: dict[str, str] = {}
    for key, value in data.items():
        if isinstance(value, bool):
            out[key] = "true" if value else "false"
        elif isinstance(value, int | float) and math.isfinite(value):
            out[key] = str(value)
        elif isinstance(value, str):
            out[key] = value
        else:
            raise ValueError(
                f"{path}: {key} must be a string, true/false or a number, got {value!r}"
            )
    return out
