"""API keys a client puts in the URL never reach the access log: uvicorn's access lines of a
real server, as ``aligner serve`` runs it (uvicorn's own log configuration)."""

from __future__ import annotations

import threading

import httpx
import pytest
import uvicorn

from services.api.app import create_app
from services.common.logs import scrub
from tests.support.api import Api
from tests.support.processes import free_port, wait_for

KEY = "alk_0123456789ab_" + "S" * 43


@pytest.mark.parametrize(
    ("target", "logged"),
    [
        ("/api/v1/jobs?api_key=abc&state=queued", "/api/v1/jobs?api_key=***&state=queued"),
        ("/healthz?KEY=x;Token=y#top", "/healthz?KEY=***;Token=***#top"),
        ("/x?monkey=1&key=", "/x?monkey=1&key=***"),
        (f"/dashboard/jobs?q={KEY}", "/dashboard/jobs?q=alk_***"),
        (f"/api/v1/jobs/{KEY}", "/api/v1/jobs/alk_***"),
        ("/api/v1/jobs?order_id=ORD-1&stage=2", "/api/v1/jobs?order_id=ORD-1&stage=2"),
    ],
)
def test_redact_blanks_credentials_and_keeps_the_rest(target: str, logged: str) -> None:
    assert scrub(target) == logged


def test_a_key_in_the_query_string_is_not_in_the_access_log(
    api: Api, capfd: pytest.CaptureFixture[str]
) -> None:
    key = api.mes["Authorization"].removeprefix("Bearer ")
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(api.settings), host="127.0.0.1", port=port, log_level="info")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 20, "uvicorn")
    try:
        base = f"http://127.0.0.1:{port}"
        listed = httpx.get(f"{base}/api/v1/jobs?api_key={key}&state=queued", headers=api.mes)
        assert listed.status_code == 200
        httpx.get(f"{base}/healthz?token=hunter2&x-api-key={key}")
        httpx.get(f"{base}/api/v1/jobs?q={key}")  # not a credential parameter: the key shape
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    captured = capfd.readouterr()
    log = captured.out + captured.err
    access = [line for line in log.splitlines() if "HTTP/1.1" in line]
    assert len(access) == 3, log
    assert key not in log and "hunter2" not in log
    assert "/api/v1/jobs?api_key=***&state=queued" in access[0]
    assert "/healthz?token=***&x-api-key=***" in access[1]
    assert "/api/v1/jobs?q=alk_***" in access[2]
