"""The service's log as JSON lines (`serve --log-level`): one object per record, with the
time, the level, the logger, the event (the message) and the fields it was logged with
(`log.info("started", extra={"fields": {...}})`), so that a log collector reads them as they
are."""

from __future__ import annotations

import json
import logging


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "time": self.formatTime(record),
            "level": record.levelname,
            "logger": record.name,
            "event": record.getMessage(),
            **getattr(record, "fields", {}),
        }
        if record.exc_info:
            doc["traceback"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def log_json(level: str = "info") -> None:
    """Log every record of the process to stderr as a JSON line, from `level` up."""
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)
