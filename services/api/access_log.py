"""Secrets out of the access log: an API key sent in the URL (``?api_key=...``; the API takes
keys only in headers, but clients try) would otherwise be written to every access-log line.

:class:`AccessLogRedactor` masks credentials in the arguments of uvicorn's access-log records
with the patterns of every log line (:func:`services.common.logs.scrub`) before any formatter
reads them, installed on the ``uvicorn.access`` logger by :func:`install` whichever handlers
the process configures.
"""

from __future__ import annotations

import logging

from services.common.logs import scrub


class AccessLogRedactor(logging.Filter):
    """Redacts the string arguments of a record (uvicorn's: client, method, target, ...)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(scrub(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.msg, str) and not record.args:
            record.msg = scrub(record.msg)
        return True


def install(logger_name: str = "uvicorn.access") -> None:
    """Put the redactor on the access logger (once per process)."""
    logger = logging.getLogger(logger_name)
    if not any(isinstance(f, AccessLogRedactor) for f in logger.filters):
        logger.addFilter(AccessLogRedactor())
