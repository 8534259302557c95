"""The OpenAPI document is the MES contract: schemathesis, against the API served by uvicorn on
PostgreSQL and Redis, finds no 5xx and no response that breaks the schema (bounded: at most 25
examples per operation, no shrinking); a client generated from it (openapi-python-client) has
clean, stable names and submits a job."""

from __future__ import annotations

import importlib
import io
import json
import re
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, Phase, settings
from schemathesis import checks

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.services.api.test_keys_cells_health_api import workers_beat
from tests.support.fixtures import empty_tables, isolated_redis
from tests.support.jobs import CURVE_CSV
from tests.support.processes import free_port, wait_for


def _spec() -> dict[str, object]:
    # The document only: the app is not started, its SQLite file is never opened.
    with tempfile.TemporaryDirectory() as tmp:
        return create_app(ApiSettings(data_dir=Path(tmp), run_sweeper=False)).openapi()


schema = schemathesis.openapi.from_dict(_spec())


class Served:
    def __init__(self, base_url: str, headers: dict[str, str]) -> None:
        self.base_url = base_url
        self.headers = headers


@pytest.fixture(scope="module")
def served(
    migrated_postgres: str, redis_url: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Served]:
    empty_tables(migrated_postgres)
    with isolated_redis(redis_url, slot=1) as broker:
        engine = make_engine(migrated_postgres)
        with make_session_factory(engine)() as session:
            _, key = keys.create_key(session, name="contract", role="admin")
        engine.dispose()
        settings_ = ApiSettings(
            database_url=migrated_postgres,
            broker_url=broker,
            data_dir=tmp_path_factory.mktemp("contract"),
            run_sweeper=False,
            max_upload_bytes=200_000,
            heartbeat_max_age_s=3600,  # the heartbeats below stand for workers all run long
        )
        workers_beat(migrated_postgres, ("compute@t", ["compute"]), ("gw@t", ["upload"]))
        port = free_port()
        server = uvicorn.Server(
            uvicorn.Config(create_app(settings_), host="127.0.0.1", port=port, log_level="warning")
        )
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        wait_for(lambda: server.started, 20, "uvicorn")
        yield Served(f"http://127.0.0.1:{port}", {"Authorization": f"Bearer {key}"})
        server.should_exit = True
        thread.join(timeout=10)


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
def test_no_server_error_and_every_response_matches_the_schema(
    case: schemathesis.Case, served: Served
) -> None:
    # Positive-data acceptance is left out: a schema-valid request may still name a file type,
    # a cell or an Idempotency-Key the API refuses with a documented 4xx.
    case.call_and_validate(
        base_url=served.base_url,
        headers=served.headers,
        excluded_checks=[checks.positive_data_acceptance],
    )


def test_operation_ids_are_the_route_names() -> None:
    operations = [op for ops in _spec()["paths"].values() for op in ops.values()]  # type: ignore[attr-defined]
    ids = [op["operationId"] for op in operations]
    assert len(ids) == len(set(ids))
    assert all(re.fullmatch(r"[a-z][a-z0-9_]*", i) for i in ids), ids
    assert {"submit_job", "list_jobs", "get_job", "list_job_events", "get_artifact",
            "approve_job", "retry_job", "cancel_job", "reupload_job", "list_job_uploads",
            "create_key", "list_controllers", "put_cell", "readyz"} <= set(ids)  # fmt: skip


def test_a_generated_client_submits_a_job(served: Served, tmp_path: Path) -> None:
    spec = tmp_path / "openapi.json"
    spec.write_text(json.dumps(_spec()))
    bin_dir = Path(sys.executable).parent
    generated = subprocess.run(
        [str(bin_dir / "openapi-python-client"), "generate", "--path", str(spec),
         "--output-path", str(tmp_path / "aligner_api"), "--meta", "none"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
        env={"PATH": f"{bin_dir}:/usr/bin:/bin"},  # its ruff post-hook: the pinned one
    )  # fmt: skip
    assert generated.returncode == 0, generated.stdout + generated.stderr
    sys.path.insert(0, str(tmp_path))
    try:
        api = importlib.import_module("aligner_api")
        submit_job = importlib.import_module("aligner_api.api.jobs.submit_job")
        get_job = importlib.import_module("aligner_api.api.jobs.get_job")
        models = importlib.import_module("aligner_api.models")
        types = importlib.import_module("aligner_api.types")
        token = served.headers["Authorization"].removeprefix("Bearer ")
        client = api.AuthenticatedClient(base_url=served.base_url, token=token)
        body = models.JobSubmission(
            order_id="GEN-1", case_id="CASE-GEN", arch=models.JobSubmissionArch.LOWER, stage=4,
            model=types.File(payload=io.BytesIO(b"ply\n"), file_name="model.ply"),
            curve=types.File(payload=io.BytesIO(CURVE_CSV), file_name="curve.csv"),
        )  # fmt: skip
        response = submit_job.sync_detailed(client=client, body=body)
        assert response.status_code == 202, response.content
        job = response.parsed
        assert isinstance(job, models.JobOut) and job.state == models.JobOutState.QUEUED
        read = get_job.sync(client=client, job_id=job.id)
        assert isinstance(read, models.JobOut)
        assert (read.order_id, read.arch, read.stage) == ("GEN-1", "lower", 4)
        assert [a.name for a in read.artifacts if a.kind == "input"]  # the files were stored
        refused = get_job.sync(client=client, job_id="NOPE")
        assert isinstance(refused, models.Problem) and refused.status == 404
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m == "aligner_api" or m.startswith("aligner_api.")]:
            del sys.modules[name]
