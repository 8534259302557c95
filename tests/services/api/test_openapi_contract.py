"""The OpenAPI document is the MES contract: schemathesis, against the API served by uvicorn on
PostgreSQL and Redis, finds no 5xx and no response that breaks the schema (bounded: at most 25
examples per operation, no shrinking)."""

from __future__ import annotations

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
