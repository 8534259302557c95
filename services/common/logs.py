"""The one logging set-up of every process: API, compute worker, gateway, CLI, ``aligner serve``.

structlog renders the standard library's records (this code's ``logging.getLogger``, uvicorn,
Celery, SQLAlchemy, warnings) and its own events through one chain of processors:

- the context bound with :func:`bind` is on every line: ``job_id``, ``order_id`` and
  ``controller`` while a task works on a job, ``request_id`` while the API serves a request;
- :func:`redact` masks secrets wherever they appear in a line: values of fields named like a
  secret, API keys (``alk_...``), passwords in URLs and ``password=...`` pairs;
- ``json`` writes one JSON object per line (production: a log shipper reads them),
  ``console`` one human line (development); both carry the time (UTC) and the level.

Lines go to standard error: the CLI keeps standard output for its results.
"""

from __future__ import annotations

import logging
import re
import sys
from typing import Any, TextIO

import structlog
from structlog.typing import EventDict, Processor

from services.common.settings import LogSettings

MASK = "***"
# Fields whose value is a secret whatever it looks like.
SECRET_FIELD = re.compile(
    r"pass(word|wd)?$|secret|token|api_?key|authorization|cookie|credential", re.IGNORECASE
)
# Secrets inside free text (messages, URLs, query strings, tracebacks).
_SECRET_TEXT = (
    (re.compile(r"alk_[A-Za-z0-9_-]+"), "alk_" + MASK),
    (re.compile(r"(?<=://)([^:/@\s]*):[^@\s/]+@"), r"\1:" + MASK + "@"),
    (
        re.compile(
            r"(?i)\b(password|passwd|pwd|secret|token|access_token|api_key|api-key|apikey"
            r"|key|auth|authorization|session)=[^\s&\"',;#]*"
        ),
        r"\1=" + MASK,
    ),
)
# Libraries that install handlers and levels of their own: theirs go to the root's instead.
_OWN_HANDLERS = ("uvicorn", "uvicorn.error", "uvicorn.access")


def scrub(text: str) -> str:
    """``text`` with API keys, URL passwords and ``name=secret`` pairs masked."""
    for pattern, replacement in _SECRET_TEXT:
        text = pattern.sub(replacement, text)
    return text


def redact(_logger: object, _method: str, event_dict: EventDict) -> EventDict:
    """structlog processor: mask secret fields and secrets inside every text value."""
    for name, value in event_dict.items():
        if name.startswith("_") or value is None:  # structlog's own (_record, ...)
            continue
        if SECRET_FIELD.search(name):
            event_dict[name] = MASK
        elif isinstance(value, str):
            event_dict[name] = scrub(value)
        elif not isinstance(value, int | float | bool):
            event_dict[name] = scrub(str(value))
    return event_dict


def _shared_processors() -> list[Processor]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.stdlib.ExtraAdder(),  # fields passed with logging's extra={...}
    ]


class _StderrHandler(logging.StreamHandler[TextIO]):
    """Writes to the ``sys.stderr`` of the moment (the CLI's tests swap it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


def configure_logging(settings: LogSettings, *, level: str | None = None) -> None:
    """Route every logger of this process through the pipeline above, at ``level`` (default:
    ``settings.log_level``). Calling it again replaces the previous set-up."""
    renderer: Processor
    if settings.log_renderer == "json":
        renderer = structlog.processors.JSONRenderer()
    else:
        renderer = structlog.dev.ConsoleRenderer(
            colors=sys.stderr.isatty(), exception_formatter=structlog.dev.plain_traceback
        )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=_shared_processors(),
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            structlog.processors.format_exc_info,  # tracebacks as text, then redacted too
            redact,
            renderer,
        ],
    )
    handler = _StderrHandler()
    handler.setFormatter(formatter)
    handler.set_name("aligner")
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == "aligner"]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level or settings.log_level)
    for name in _OWN_HANDLERS:
        library = logging.getLogger(name)
        library.handlers.clear()
        library.propagate = True
        library.setLevel(logging.NOTSET)  # the level is ALIGNER_LOG_LEVEL's
    logging.captureWarnings(True)
    structlog.configure(
        processors=[
            *_shared_processors(),
            structlog.stdlib.PositionalArgumentsFormatter(),
            structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
        ],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=True,
    )


def bind(**fields: Any) -> None:
    """Put ``fields`` on every line this thread (or asyncio task) logs until :func:`clear`."""
    structlog.contextvars.bind_contextvars(**fields)


def clear() -> None:
    structlog.contextvars.clear_contextvars()
