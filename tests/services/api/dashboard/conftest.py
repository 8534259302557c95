"""The dashboard against a real database (SQLite embedded and PostgreSQL), through the app the
API builds."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from services.api.app import create_app
from services.api.dashboard.routes import DashboardConfig
from services.api.settings import ApiSettings
from services.common import keys as keys_service
from services.common.storage import ArtifactStore
from tests.support.fixtures import Sent


@dataclass
class Dash:
    app: FastAPI
    client: TestClient
    sessions: sessionmaker[Session]
    store: ArtifactStore
    sent: Sent
    db_url: str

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
    app = create_app(settings)
    sent = Sent()
    # Server-side tests consume nothing from the broker: record what the actions enqueue.
    app.state.context.dispatch = sent
    # Counters fresh on every request: the tests change the data between two pages.
    app.state.dashboard_config = DashboardConfig(counters_ttl_s=0)
    with TestClient(app) as client:
        yield Dash(app, client, app.state.context.sessions, app.state.context.store, sent, db_url)
