"""Keys and cells (admin), health checks."""

from __future__ import annotations

import re
from pathlib import Path

import anyio
import anyio.to_thread
import httpx
import pytest
from standardwebhooks import Webhook

from services.common import heartbeats, webhooks
from services.common.db import make_engine, make_session_factory
from services.common.models import ApiKey
from tests.services.api.test_jobs_api import assert_problem, post
from tests.support import jobs as jobs_factory
from tests.support.api import Api, make_api
from tests.support.receivers import Receiver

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


def test_a_key_gets_a_webhook_secret_shown_once_and_rotated_with_an_overlap(
    postgres_db: str, redis_db: str, tmp_path: Path
) -> None:
    for api in make_api(postgres_db, redis_db, tmp_path, callback_allow="127.0.0.0/8"):
        created = api.client.post(
            "/api/v1/keys", json={"name": "line 3", "role": "mes"}, headers=api.admin
        ).json()
        key_id, first = created["id"], created["webhook_secret"]
        assert first.startswith("whsec_") and created["webhook_signing"] == "own"
        listed = api.client.get("/api/v1/keys", headers=api.admin).json()
        assert all("webhook_secret" not in k for k in listed)
        assert first not in str(listed)
        engine = make_engine(api.settings.db_url)
        sessions = make_session_factory(engine)
        with sessions() as session:  # sealed in the database, not in clear
            sealed = session.get(ApiKey, key_id).webhook_secret_sealed  # type: ignore[union-attr]
        assert sealed and first.removeprefix("whsec_") not in sealed

        rotate = f"/api/v1/keys/{key_id}/webhook-secret/rotate"
        finish = f"/api/v1/keys/{key_id}/webhook-secret/finish-rotation"
        rotated = api.client.post(rotate, headers=api.admin)
        assert rotated.status_code == 200, rotated.text
        second = rotated.json()["webhook_secret"]
        assert second != first and rotated.json()["webhook_rotation_started_at"]
        assert_problem(api.client.post(rotate, headers=api.admin), 409, "in progress")

        # A job of this key: its webhook verifies with either secret during the rotation.
        r = Receiver()
        try:
            headers = {"Authorization": f"Bearer {created['key']}"}
            job_id = post(api, headers=headers, callback_url=r.url).json()["id"]
            jobs_factory.fail(sessions, job_id, "model.ply: not a PLY file")
            assert webhooks.deliver_due(sessions, api.settings) == 1
        finally:
            r.close()
        sent_headers, body = r.received[0]
        for secret in (first, second):
            assert Webhook(secret).verify(body, sent_headers)["job_id"] == job_id

        done = api.client.post(finish, headers=api.admin)
        assert done.status_code == 200 and done.json()["webhook_rotation_started_at"] is None
        assert_problem(api.client.post(finish, headers=api.admin), 409, "no webhook secret")
        assert_problem(
            api.client.post("/api/v1/keys/nope/webhook-secret/rotate", headers=api.admin),
            404,
            "no key nope",
        )
        assert_problem(api.client.post(rotate, headers=api.operator), 403, "needs admin")
        engine.dispose()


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


@pytest.mark.parametrize(
    ("content", "detail"),
    [
        ("a = " + "[" * 5000 + "]" * 5000, "cell.toml: not a cell profile: arrays or tables"),
        ("a = " + "{b = " * 5000 + "1" + "}" * 5000, "nested too deeply"),
        ("[robot\nname = 1", "cell.toml: not valid TOML"),
        ('name = "\\x"', "cell.toml: not valid TOML"),
    ],
    ids=["nested-arrays", "nested-tables", "bad-header", "bad-escape"],
)
def test_malformed_cell_toml_is_422_naming_the_problem(api: Api, content: str, detail: str) -> None:
    response = api.client.put("/api/v1/cells/deep", json={"content": content}, headers=api.admin)
    assert_problem(response, 422, detail)
    assert api.client.get("/api/v1/cells/deep", headers=api.admin).status_code == 404


def test_a_json_body_nested_too_deeply_is_refused_not_a_500(api: Api) -> None:
    deep = '{"content": ' + "[" * 100_000 + "]" * 100_000 + "}"
    response = api.client.put(
        "/api/v1/cells/deep",
        content=deep,
        headers={**api.admin, "content-type": "application/json"},
    )
    assert response.status_code in (400, 422), response.text
    assert response.headers["content-type"] == "application/problem+json"


def test_healthz_answers_while_every_worker_thread_is_busy(api: Api) -> None:
    """Sync routes run in the thread pool; /healthz must not wait for a thread (slow requests
    holding every thread once pushed it to 9 s)."""
    app = api.client.app

    async def probe() -> tuple[httpx.Response, bool]:
        limiter = anyio.to_thread.current_default_thread_limiter()
        holders = [object() for _ in range(int(limiter.total_tokens))]
        for holder in holders:
            await limiter.acquire_on_behalf_of(holder)
        try:
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://api") as client:
                with anyio.fail_after(20):
                    health = await client.get("/healthz")
                # The check can fail: a route that needs a thread does wait.
                with anyio.move_on_after(0.5) as waited:
                    await client.get("/api/v1/jobs", headers=api.mes)
        finally:
            for holder in holders:
                limiter.release_on_behalf_of(holder)
        return health, waited.cancelled_caught

    health, jobs_waited = anyio.run(probe)
    assert health.status_code == 200 and health.json() == {"status": "ok"}
    assert jobs_waited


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
