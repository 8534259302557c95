"""The dashboard against a real database (SQLite embedded and PostgreSQL), through the app the
API builds, with the dashboard router included."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import delete
from sqlalchemy.orm import Session, sessionmaker

from services.api.app import ROUTER_MODULES, create_app
from services.api.dashboard.routes import DashboardConfig
from services.api.settings import ApiSettings
from services.common import keys as keys_service
from services.common.db import make_engine
from services.common.models import Base
from services.common.storage import ArtifactStore
from tests.services.api.dashboard.seed import Sent
from tests.services.common.helpers import fresh_postgres_database, upgrade_to_head

DASHBOARD_ROUTER = "services.api.dashboard.routes"


def router_modules() -> tuple[str, ...]:
    """The API's routers plus the dashboard's (until create_app lists it itself)."""
    if DASHBOARD_ROUTER in ROUTER_MODULES:
        return ROUTER_MODULES
    return (*ROUTER_MODULES, DASHBOARD_ROUTER)


@pytest.fixture(scope="session")
def dashboard_sqlite_url(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('dash-db') / 'aligner.db'}"
    upgrade_to_head(url)
    return url


@pytest.fixture(scope="session")
def dashboard_postgres_url(postgres_url: str) -> Iterator[str]:
    with fresh_postgres_database(postgres_url) as url:
        upgrade_to_head(url)
        yield url


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest) -> str:
    """An empty database at head."""
    url: str = request.getfixturevalue(f"dashboard_{request.param}_url")
    engine = make_engine(url)
    with engine.begin() as conn:
        for table in reversed(Base.metadata.sorted_tables):
            conn.execute(delete(table))
    engine.dispose()
    return url


@dataclass
class Dash:
    app: FastAPI
    client: TestClient
    sessions: sessionmaker[Session]
    store: ArtifactStore
    sent: Sent

    def key(self, role: str = "operator", name: str = "ann") -> str:
        with self.sessions() as s:
            _, key = keys_service.create_key(s, name=name, role=role)
        return key

    def login(self, key: str | None = None) -> str:
        """Sign in through the login form; returns the session's CSRF token."""
        key = key or self.key()
        page = self.client.get("/login")
        token = csrf_of(page.text)
        response = self.client.post(
            "/login", data={"api_key": key, "csrf_token": token}, follow_redirects=False
        )
        assert response.status_code == 303, response.text
        return csrf_of(self.client.get("/dashboard/jobs").text)


def csrf_of(html: str) -> str:
    match = re.search(r'name="csrf_token" value="([^"]+)"', html)
    assert match, "no CSRF token in the page"
    return match.group(1)


@pytest.fixture
def dash(db_url: str, tmp_path: Path) -> Iterator[Dash]:
    settings = ApiSettings(data_dir=tmp_path / "data", database_url=db_url, run_sweeper=False)
    app = create_app(settings, router_modules=router_modules())
    sent = Sent()
    # Server-side tests consume nothing from the broker: record what the actions enqueue.
    app.state.context.dispatch = sent
    # Counters fresh on every request: the tests change the data between two pages.
    app.state.dashboard_config = DashboardConfig(counters_ttl_s=0)
    with TestClient(app) as client:
        yield Dash(app, client, app.state.context.sessions, app.state.context.store, sent)
