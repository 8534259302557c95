"""The API against a real PostgreSQL database and a real Redis broker (no worker here)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import redis
from fastapi.testclient import TestClient

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.services.common.conftest import empty_tables, migrated_postgres  # noqa: F401

# A database of its own on the shared Redis, one per pytest-xdist worker (the tests count
# the messages queued there).
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
REDIS_DB = (13, 12, 1, 2, 3, 4, 5, 6, 7, 8)[_WORKER % 10]


@dataclass
class Api:
    client: TestClient
    settings: ApiSettings
    admin: dict[str, str]
    operator: dict[str, str]
    mes: dict[str, str]
    mes2: dict[str, str]


@pytest.fixture
def broker_url(redis_url: str) -> Iterator[str]:
    url = redis_url.rsplit("/", 1)[0] + f"/{REDIS_DB}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


def make_api(db_url: str, broker: str, data_dir: Path, **overrides: object) -> Iterator[Api]:
    settings = ApiSettings(
        database_url=db_url,
        broker_url=broker,
        data_dir=data_dir,
        run_sweeper=False,
        **overrides,  # type: ignore[arg-type]
    )
    engine = make_engine(db_url)
    headers = {}
    with make_session_factory(engine)() as session:
        for name, role in (("admin", "admin"), ("op", "operator"), ("mes", "mes"), ("mes2", "mes")):
            _, key = keys.create_key(session, name=name, role=role)
            headers[name] = {"Authorization": f"Bearer {key}"}
    engine.dispose()
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield Api(
            client, settings, headers["admin"], headers["op"], headers["mes"], headers["mes2"]
        )


@pytest.fixture
def api(migrated_postgres: str, broker_url: str, tmp_path: Path) -> Iterator[Api]:  # noqa: F811
    empty_tables(migrated_postgres)
    yield from make_api(migrated_postgres, broker_url, tmp_path / "data", max_upload_bytes=64_000)
