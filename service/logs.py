"""Structured logs: one JSON object a line, with the request id of the request being served."""

from __future__ import annotations

import asyncio
import contextvars
import json
import logging
import sys
import time

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)

_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", "request_id", ...extra}``; ``extra=`` fields are merged in."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = request_id.get()
        if rid is not None:
            entry["request_id"] = rid
        for key, value in vars(record).items():
            if key not in _STANDARD and not key.startswith("_"):
                entry[key] = value
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def configure(level: str = "INFO") -> None:
    """Send the ``service`` loggers to stderr as JSON lines (idempotent)."""
    logger = logging.getLogger("service")
    logger.setLevel(level)
    if not any(getattr(h, "_pcs_json", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
        handler._pcs_json = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.propagate = False
    server_log = logging.getLogger("uvicorn.error")
    if not any(isinstance(f, CutOffFilter) for f in server_log.filters):
        server_log.addFilter(CutOffFilter())


class CutOffFilter(logging.Filter):
    """uvicorn logs every request its graceful-shutdown timeout cancels as ``Exception in ASGI application`` with
    the ``CancelledError``'s traceback, an ERROR. The app has already answered such a request, unless its response
    had started (a JSON 503 ``not_ready``, ``middleware.RequestContextMiddleware``), and lets the cancellation
    through, as a cancelled task must. This
    filter turns that one record into one WARNING line without a traceback; uvicorn's own ERROR line, ``Cancel N
    running task(s), timeout graceful shutdown exceeded``, is kept. Any other record passes unchanged."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if (isinstance(exc, asyncio.CancelledError) and record.getMessage().startswith("Exception in ASGI")
                and "graceful shutdown" in str(exc)):  # uvicorn's cancel message; any other cancellation is a bug
            record.msg, record.args = ("a request was cut off at the graceful-shutdown timeout (answered 503 "
                                       "not_ready unless its response had started)"), None
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info, record.exc_text = None, None
        return True
