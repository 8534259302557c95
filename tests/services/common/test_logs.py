"""The one logging set-up: JSON or human lines on stderr with time and level, bound fields on
every line (the standard library's and uvicorn's records too), secrets masked wherever they
appear."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Iterator

import pytest
import structlog

from services.common import logs
from services.common.settings import BaseServiceSettings, LogSettings

KEY = "alk_0123456789ab_" + "S" * 43


@pytest.fixture(autouse=True)
def restored_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    logs.clear()
    structlog.reset_defaults()
    logging.captureWarnings(False)


def json_lines(err: str) -> list[dict[str, object]]:
    return [json.loads(line) for line in err.splitlines() if line.startswith("{")]


def test_production_mode_writes_json_lines_and_dev_mode_human_lines(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert (
        BaseServiceSettings(
            mode="production", webhook_secret="x", webhook_secrets_key="y"
        ).log_renderer
        == "json"
    )
    assert BaseServiceSettings().log_renderer == "console"
    assert LogSettings(mode="production", log_format="console").log_renderer == "console"

    logs.configure_logging(LogSettings(log_format="json"))
    logging.getLogger("services.worker.tasks").info("stage %s done", "register")
    logging.getLogger("uvicorn.access").info('127.0.0.1 - "GET /healthz HTTP/1.1" 200')
    logging.getLogger("sqlalchemy.engine").debug("below the level: not written")
    out, err = capsys.readouterr()
    assert out == ""  # standard output is the CLI's results
    first, second = json_lines(err)
    assert first["event"] == "stage register done" and first["level"] == "info"
    assert first["logger"] == "services.worker.tasks"
    assert str(first["timestamp"]).endswith("Z")
    assert second["logger"] == "uvicorn.access"
    assert "below the level" not in err

    logs.configure_logging(LogSettings(), level="WARNING")  # replaces the JSON set-up
    logging.getLogger("x").info("quiet")
    logging.getLogger("x").warning("loud")
    err = capsys.readouterr().err
    assert "quiet" not in err and "{" not in err
    [line] = err.splitlines()
    assert "[warning" in line and "loud" in line and line[:4].isdigit()


def test_bound_fields_are_on_every_line_of_their_thread_only(
    capsys: pytest.CaptureFixture[str],
) -> None:
    logs.configure_logging(LogSettings(log_format="json"))
    logs.bind(job_id="J-1", order_id="ORD-1", controller="cell-1")

    def other_thread() -> None:
        logging.getLogger("t").info("elsewhere")

    thread = threading.Thread(target=other_thread)
    thread.start()
    thread.join()
    logging.getLogger("services.worker.tasks").warning("here")
    structlog.get_logger("native").info("native")
    logs.bind(request_id="r-1")
    logging.getLogger("uvicorn.error").error("in a request")
    logs.clear()
    logging.getLogger("t").info("after")
    elsewhere, here, native, request, after = json_lines(capsys.readouterr().err)
    assert "job_id" not in elsewhere and "job_id" not in after
    for line in (here, native, request):
        assert (line["job_id"], line["order_id"], line["controller"]) == ("J-1", "ORD-1", "cell-1")
    assert request["request_id"] == "r-1" and "request_id" not in native


def test_secrets_are_masked_in_messages_fields_urls_and_tracebacks(
    capsys: pytest.CaptureFixture[str],
) -> None:
    logs.configure_logging(LogSettings(log_format="json"))
    log = logging.getLogger("services.api")
    log.warning("key %s used", KEY)
    log.warning("GET /api/v1/jobs?api_key=%s&limit=5 and token=abc123", KEY)
    log.warning("broker postgresql+psycopg://aligner:pg-pass@db:5432/aligner")
    log.warning("login", extra={"password": "hunter2", "session_secret": "s", "user": "op"})
    structlog.get_logger("native").info("connect", api_key=KEY, authorization="Bearer x", n=3)
    try:
        raise ValueError(f"bad key {KEY}")
    except ValueError:
        log.exception("failed")
    err = capsys.readouterr().err
    for secret in (KEY, "S" * 43, "pg-pass", "hunter2", "abc123", "Bearer x"):
        assert secret not in err, secret
    key, query, url, login, native, failed = json_lines(err)
    assert key["event"] == "key alk_*** used"
    assert query["event"] == "GET /api/v1/jobs?api_key=***&limit=5 and token=***"
    assert url["event"] == "broker postgresql+psycopg://aligner:***@db:5432/aligner"
    assert (login["password"], login["session_secret"], login["user"]) == ("***", "***", "op")
    assert (native["api_key"], native["authorization"], native["n"]) == ("***", "***", 3)
    assert "ValueError: bad key alk_***" in str(failed["exception"])


def test_warnings_go_through_the_same_lines(capsys: pytest.CaptureFixture[str]) -> None:
    import warnings

    logs.configure_logging(LogSettings(log_format="json"))
    warnings.warn("a deprecated call", UserWarning, stacklevel=1)
    [line] = json_lines(capsys.readouterr().err)
    assert line["logger"] == "py.warnings" and "a deprecated call" in str(line["event"])


def test_scrub_leaves_ordinary_text_alone() -> None:
    text = "job J-1 stored under storage_key=ab12 at http://host:8000/api (monkey=1)"
    assert logs.scrub(text) == text
