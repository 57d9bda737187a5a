"""Structured log lines: one event per line, ``event=name key=value ...`` or JSON."""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any


def log_event(
    logger: logging.Logger, event: str, *, level: int = logging.INFO, **fields: Any
) -> None:
    """Log ``event`` with ``fields``; the formatter decides text or JSON rendering."""
    logger.log(level, event, extra={"fedrl_fields": fields})


def _text_value(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return json.dumps(text) if (not text or any(c in text for c in ' ="')) else text


class TextFormatter(logging.Formatter):
    """``2026-12-13T13:20:38Z INFO event=aggregated version=3 ...`` (logfmt style)."""

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fedrl_fields", {})
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        parts = [f"{stamp}Z", record.levelname, f"event={record.getMessage()}"]
        parts += [f"{k}={_text_value(v)}" for k, v in fields.items()]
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
