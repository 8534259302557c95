"""Secrets out of the access log: an API key sent in the URL (``?api_key=...``; the API takes
keys only in headers, but clients try) would otherwise be written to every access-log line.

:func:`redact` blanks the values of query parameters that carry credentials and anything
shaped like one of this service's keys; :class:`AccessLogRedactor` applies it to the
arguments of uvicorn's access-log records (the formatters read them one by one), installed on
the ``uvicorn.access`` logger by :func:`install` whichever handlers the process configures.
"""

from __future__ import annotations

import logging
import re

REDACTED = "REDACTED"
# Query parameters whose value is a credential, by the names clients use for them.
SECRET_PARAMS = (
    "key",
    "api_key",
    "api-key",
    "apikey",
    "x-api-key",
    "token",
    "access_token",
    "auth",
    "authorization",
    "password",
    "secret",
    "session",
)
_SECRET_PARAM = re.compile(
    r"(?P<name>(?:^|[?&;])(?:" + "|".join(map(re.escape, SECRET_PARAMS)) + r")=)[^&;#\s\"]*",
    re.IGNORECASE,
)
_KEY = re.compile(r"alk_[a-z0-9]{12}_[A-Za-z0-9_-]{43}")  # services.common.keys' format


def redact(text: str) -> str:
    """``text`` (a request target, a log argument) with credentials replaced by REDACTED."""
    return _KEY.sub(REDACTED, _SECRET_PARAM.sub(rf"\g<name>{REDACTED}", text))


class AccessLogRedactor(logging.Filter):
    """Redacts the string arguments of a record (uvicorn's: client, method, target, ...)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.msg, str) and not record.args:
            record.msg = redact(record.msg)
        return True


def install(logger_name: str = "uvicorn.access") -> None:
    """Put the redactor on the access logger (once per process)."""
    logger = logging.getLogger(logger_name)
    if not any(isinstance(f, AccessLogRedactor) for f in logger.filters):
        logger.addFilter(AccessLogRedactor())
