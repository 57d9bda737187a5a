"""Structured log lines: one event per line, ``event=name key=value ...`` or JSON.

Keys and values may come from clients (ids, capabilities, messages that quote them), so the
text format escapes them: a value with anything but printable ASCII other than space, quote
or ``=`` is written as a JSON string (newlines become ``\n``), and a key is reduced to
``[A-Za-z0-9_.-]``. No client can forge a line or a field.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
from typing import Any

_PLAIN = re.compile(r"[!#-<>-~]+")  # printable ASCII without space, '"' and '=' (fullmatch)
_KEY_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


def log_event(
    logger: logging.Logger, event: str, *, level: int = logging.INFO, **fields: Any
) -> None:
    """Log ``event`` with ``fields``; the formatter decides text or JSON rendering."""
    logger.log(level, event, extra={"fedrl_fields": fields})


class LogBudget:
    """A token bucket for log lines that clients can cause: at most ``burst`` lines at once and
    ``rate`` per second after, so no client floods the log (and its disk) by calling in a loop.
    Not thread-safe: one per event loop."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self._tokens = float(burst)
        self._at = time.monotonic()
        self._suppressed = 0

    def take(self) -> int | None:
        """``None``: drop this line; else log it, with this many dropped since the last one."""
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
        self._at = now
        if self._tokens < 1.0:
            self._suppressed += 1
            return None
        self._tokens -= 1.0
        dropped, self._suppressed = self._suppressed, 0
        return dropped


def _text_value(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return text if _PLAIN.fullmatch(text) else json.dumps(text)


def _text_key(key: str) -> str:
    return _KEY_UNSAFE.sub("_", key)[:64] or "_"


class TextFormatter(logging.Formatter):
    """``2026-12-13T13:20:38Z INFO event=aggregated version=3 ...`` (logfmt style)."""

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fedrl_fields", {})
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        parts = [f"{stamp}Z", record.levelname, f"event={_text_value(record.getMessage())}"]
        parts += [f"{_text_key(k)}={_text_value(v)}" for k, v in fields.items()]
        line = " ".join(parts)
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ``{"ts": ..., "level": ..., "event": ..., **fields}``."""

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fedrl_fields", {})
        data = {"ts": record.created, "level": record.levelname, "event": record.getMessage()}
        data.update(fields)
        if record.exc_info:
            data["exception"] = self.formatException(record.exc_info)
        return json.dumps(data, default=str)


def configure(fmt: str, level: int = logging.INFO) -> None:
    """Send the ``fedserver`` logger's lines to stderr in the chosen format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    logger = logging.getLogger("fedserver")
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False
