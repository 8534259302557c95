"""/metrics (operator key): gauges read at scrape time (jobs per state, queue depth, 0/1 for the
database and the broker), the HTTP figures of every API process (two real uvicorn processes
sharing the multiprocess directory), and the request id of every response."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx

from services.api.app import create_app, request_id_of
from services.api.routes.metrics import StateCollector
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.services.api.test_jobs_api import assert_problem, post
from tests.services.api.test_keys_cells_health_api import workers_beat
from tests.support.api import Api, make_api, metric
from tests.support.processes import REPO_ROOT, free_port, service_env, terminate, wait_for


def scrape(api: Api) -> str:
    response = api.client.get("/metrics", headers=api.operator)
    assert response.status_code == 200, response.text
    return response.text


def test_metrics_report_jobs_by_state_queue_depth_and_what_is_up(api: Api) -> None:
    assert_problem(api.client.get("/metrics"), 401, "API key")
    assert_problem(api.client.get("/metrics", headers=api.mes), 403, "operator")
    posted = {"route": "/api/v1/jobs", "method": "POST", "status": "202"}
    before = metric(scrape(api), "aligner_http_requests_total", **posted)  # other tests' too
    assert post(api).status_code == 202
    workers_beat(api.settings.db_url, ("compute@h", ["compute"]))
    text = scrape(api)
    assert metric(text, "aligner_jobs", state="queued") == 1
    assert metric(text, "aligner_jobs", state="done") == 0
    assert 'aligner_jobs{state="done"} 0.0' in text  # every state, waiting ones too
    assert metric(text, "aligner_queue_depth", queue="compute") == 1
    assert metric(text, "aligner_queue_depth", queue="upload") == 0
    assert metric(text, "aligner_database_up") == 1 and metric(text, "aligner_broker_up") == 1
    assert metric(text, "aligner_queue_consumers_up", queue="compute") == 1
    assert 'aligner_queue_consumers_up{queue="upload"} 0.0' in text
    assert metric(text, "aligner_http_requests_total", **posted) == 1 + before
    assert metric(text, "aligner_http_request_duration_seconds_count", route="/api/v1/jobs") >= 1
    assert "-1" not in text.split("aligner_queue_depth", 1)[1]


def test_an_unreachable_broker_is_0_not_a_fake_depth(postgres_db: str, tmp_path: Path) -> None:
    for api in make_api(postgres_db, "redis://127.0.0.1:1/0", tmp_path):
        text = scrape(api)
        assert metric(text, "aligner_broker_up") == 0
        assert metric(text, "aligner_database_up") == 1
        assert "aligner_queue_depth{" not in text


def test_an_unreachable_database_is_0(tmp_path: Path) -> None:
    # The scrape key itself is checked in the database, so the collector is asked directly.
    settings = ApiSettings(
        database_url=f"postgresql+psycopg://aligner@127.0.0.1:{free_port()}/none",
        broker_url="redis://127.0.0.1:1/0",
        data_dir=tmp_path,
        run_sweeper=False,
    )
    app = create_app(settings)
    families = {f.name: f for f in StateCollector(app.state.context).collect()}
    assert families["aligner_database_up"].samples[0].value == 0
    assert families["aligner_broker_up"].samples[0].value == 0
    assert "aligner_jobs" not in families


def test_every_response_carries_a_request_id_sane_ones_are_kept(api: Api) -> None:
    kept = api.client.get("/healthz", headers={"X-Request-ID": "mes-42:retry.1"})
    assert kept.headers["x-request-id"] == "mes-42:retry.1"
    made = api.client.get("/healthz").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    assert api.client.get("/healthz").headers["x-request-id"] != made
    for bad in ("x" * 129, "a b", "id\r\nX-Evil: 1", "<script>", ""):
        assert request_id_of([(b"x-request-id", bad.encode())]) != bad
    problem = api.client.get("/api/v1/jobs/J-NOPE", headers={**api.mes, "X-Request-ID": "r-404"})
    assert problem.status_code == 404 and problem.headers["x-request-id"] == "r-404"


def test_two_api_processes_are_counted_together(
    postgres_db: str, redis_db: str, tmp_path: Path
) -> None:
    """uvicorn --workers 2: each request is counted by the process that served it, and every
    scrape, whichever process answers it, shows the sum."""
    directory = tmp_path / "metrics"
    directory.mkdir()
    engine = make_engine(postgres_db)
    with make_session_factory(engine)() as session:
        _, key = keys.create_key(session, name="prometheus", role="operator")
    engine.dispose()
    port = free_port()
    env = service_env(
        ALIGNER_DATABASE_URL=postgres_db,
        ALIGNER_BROKER_URL=redis_db,
        ALIGNER_DATA_DIR=str(tmp_path / "data"),
        ALIGNER_RUN_SWEEPER="false",
        PROMETHEUS_MULTIPROC_DIR=str(directory),
    )
    log = (tmp_path / "api.log").open("wb")
    server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.api.main:app_from_env",
         "--port", str(port), "--workers", "2"],
        cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:

        def up() -> bool:
            try:
                return httpx.get(f"{base}/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 60, "two API processes")
        sent = 1

        def both_served() -> bool:
            nonlocal sent
            # A new connection each time, so either process may accept it.
            assert httpx.get(f"{base}/healthz", timeout=5).status_code == 200
            sent += 1
            return len({p.name.split("_")[1] for p in directory.glob("counter_*.db")}) == 2

        wait_for(both_served, 60, "requests served by both processes", step=0)
        for _ in range(3):  # whichever process answers the scrape
            text = (
                httpx.get(f"{base}/metrics", headers={"X-API-Key": key}, timeout=10)
                .raise_for_status()
                .text
            )
            assert metric(text, "aligner_http_requests_total", route="/healthz") == sent
    finally:
        terminate(server)
        log.close()
