"""Keys and cells (admin), health checks."""

from __future__ import annotations

import re
from pathlib import Path

from services.common import heartbeats
from services.common.db import make_engine, make_session_factory
from tests.services.api.test_jobs_api import assert_problem, post
from tests.support.api import Api, make_api

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_CELL = REPO_ROOT / "examples" / "cells" / "default.toml"


def test_admin_creates_lists_and_revokes_keys(api: Api) -> None:
    created = api.client.post(
        "/api/v1/keys", json={"name": "line 2", "role": "mes"}, headers=api.admin
    )
    assert created.status_code == 201
    key = created.json()["key"]
    assert api.client.get("/api/v1/jobs", headers={"X-API-Key": key}).status_code == 200
    listed = api.client.get("/api/v1/keys", headers=api.admin).json()
    assert "key" not in listed[0] and len(listed) == 5
    revoked = api.client.delete(f"/api/v1/keys/{created.json()['id']}", headers=api.admin)
    assert revoked.json()["revoked_at"] is not None
    assert_problem(api.client.get("/api/v1/jobs", headers={"X-API-Key": key}), 401, "revoked")
    assert_problem(
        api.client.post("/api/v1/keys", json={"name": "x", "role": "root"}, headers=api.admin),
        422,
        "role",
    )
    assert_problem(api.client.get("/api/v1/keys", headers=api.operator), 403, "needs admin")


def test_nul_and_control_characters_are_422_not_500(api: Api) -> None:
    # Found by the schemathesis contract run: PostgreSQL text cannot hold U+0000.
    for name in ("bad\x00name", "line\n2"):
        response = api.client.post(
            "/api/v1/keys", json={"name": name, "role": "mes"}, headers=api.admin
        )
        assert_problem(response, 422, "name")
    in_filter = api.client.get("/api/v1/jobs", params={"order_id": "A\x00B"}, headers=api.admin)
    assert_problem(in_filter, 422, "text values may not contain NUL characters")


def test_cells_are_validated_by_the_engine(api: Api) -> None:
    content = DEFAULT_CELL.read_text()
    put = api.client.put(
        "/api/v1/cells/cell-1", json={"content": content, "filename": "default.toml"},
        headers=api.admin,
    )  # fmt: skip
    assert put.status_code == 201, put.text
    again = api.client.put("/api/v1/cells/cell-1", json={"content": content}, headers=api.admin)
    assert again.status_code == 200
    assert [c["name"] for c in api.client.get("/api/v1/cells", headers=api.mes).json()] == [
        "cell-1"
    ]
    broken = re.sub(r"(?m)^diameter_mm\s*=\s*[0-9.]+", "diameter_mm = -1.0", content)
    assert broken != content
    bad = api.client.put("/api/v1/cells/cell-2", json={"content": broken}, headers=api.admin)
    assert_problem(bad, 422, "diameter_mm")
    assert_problem(
        api.client.put("/api/v1/cells/cell-3", json={"content": "not = [toml"}, headers=api.admin),
        422,
        "TOML",
    )
    assert_problem(api.client.get("/api/v1/cells/cell-2", headers=api.mes), 404, "no cell")
    assert post(api, cell="cell-1").status_code == 202


def test_health_and_readiness_follow_the_workers_heartbeats(api: Api) -> None:
    assert api.client.get("/healthz").json() == {"status": "ok"}
    assert_problem(api.client.get("/readyz"), 503, "no worker consumes the compute and upload")
    workers_beat(api.settings.db_url, ("compute@t", ["compute"]))
    assert_problem(api.client.get("/readyz"), 503, "no worker consumes the upload queue")
    workers_beat(api.settings.db_url, ("gateway@t", ["upload"]))
    ready = api.client.get("/readyz")
    assert ready.status_code == 200 and ready.json() == {
        "status": "ready", "database": "ok", "broker": "ok", "artifact_store": "ok"
    }  # fmt: skip
    with make_session_factory(make_engine(api.settings.db_url))() as session:
        heartbeats.forget(session, "compute@t")  # the compute worker stopped
    assert_problem(api.client.get("/readyz"), 503, "no worker consumes the compute queue")


def workers_beat(db_url: str, *workers: tuple[str, list[str]]) -> None:
    """The heartbeats workers write while they consume."""
    engine = make_engine(db_url)
    with make_session_factory(engine)() as session:
        for name, queues in workers:
            heartbeats.beat(session, name, queues, pid=1)
    engine.dispose()


def test_readiness_is_503_when_the_broker_is_unreachable(postgres_db: str, tmp_path: Path) -> None:
    dead_broker = "redis://127.0.0.1:1/0"
    for api in make_api(postgres_db, dead_broker, tmp_path):
        assert_problem(api.client.get("/readyz"), 503, "broker unreachable")
