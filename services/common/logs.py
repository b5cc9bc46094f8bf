"""Structured logs: one JSON object per line on stderr (or plain text), tagged by service."""

from __future__ import annotations

import json
import logging
import sys
import time

_RESERVED = set(vars(logging.makeLogRecord({})))
MAX_LOGGED_CHARS = 300  # of one value that came from a request or a bus message
MAX_LINE_FIELD_CHARS = 16384  # of any field of a log line: a backstop for a value nobody clipped


def clip(value: object, limit: int = MAX_LOGGED_CHARS) -> str:
    """A value from untrusted input (a request, a bus message, a file a peer wrote) as it may be
    logged or put in an error: its text, cut to limit characters with the length it had. One
    helper, so no peer can make a log line (or a refusal) as long as its message."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        raw = bytes(value[: limit + 1])
        return repr(raw[:limit]) + (f"... ({len(value)} bytes)" if len(value) > limit else "")
    text = value if isinstance(value, str) else str(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


def _bounded(value: object) -> object:
    """A log field as written: scalars as they are, strings and containers clipped, anything else
    (an exception, bytes, an object) as its clipped str (json.dumps would write it whole)."""
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if isinstance(value, str):
        return clip(value, MAX_LINE_FIELD_CHARS) if len(value) > MAX_LINE_FIELD_CHARS else value
    if isinstance(value, (list, tuple, dict)):
        return clip(str(value), MAX_LINE_FIELD_CHARS) if len(str(value)) > MAX_LINE_FIELD_CHARS else value
    return clip(str(value), MAX_LINE_FIELD_CHARS)


class JsonFormatter(logging.Formatter):
    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "service": self.service,
            "logger": record.name,
            "msg": _bounded(record.getMessage()),
        }
        out.update({k: _bounded(v) for k, v in vars(record).items() if k not in _RESERVED and not k.startswith("_")})
        if record.exc_info:
            out["exc"] = _bounded(self.formatException(record.exc_info))
        return json.dumps(out, default=str)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return str(_bounded(super().format(record)))


def setup_logging(service: str, level: str = "INFO", fmt: str = "json") -> logging.Logger:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter(service))
    else:
        handler.setFormatter(TextFormatter(f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    return logging.getLogger(f"htnlift.{service}")
