"""Controller routes and upload history through the real API app (PostgreSQL, Redis)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.db import make_engine, make_session_factory
from services.common.storage import LocalArtifactStore
from services.jobs import messages
from services.robot_gateway import service
from services.robot_gateway.settings import GatewaySettings
from services.robot_gateway.tasks import GatewayContext, run_check
from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, VALID_MODULE, Rig, start_rig
from tests.support import jobs as factory
from tests.support.api import Api
from tests.support.fixtures import Sent


@pytest.fixture
def rws1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Rig]:
    monkeypatch.setenv("ALIGNER_ROBOT_API_TEST_USER", USERNAME)
    monkeypatch.setenv("ALIGNER_ROBOT_API_TEST_PASSWORD", PASSWORD)
    rig = start_rig("rws1", tmp_path / "controller")
    yield rig
    rig.server.stop()  # type: ignore[attr-defined]


def body(rig: Rig, **extra: object) -> dict[str, object]:
    return {
        "name": "cell-a", "protocol": rig.protocol, "host": rig.endpoint.host,
        "port": rig.endpoint.port, "remote_dir": rig.remote_dir,
        "username_env": "ALIGNER_ROBOT_API_TEST_USER",
        "password_env": "ALIGNER_ROBOT_API_TEST_PASSWORD", **extra,
    }  # fmt: skip


def test_admin_registers_lists_and_tests_a_controller(api: Api, rws1: Rig) -> None:
    created = api.client.post("/api/v1/controllers", json=body(rws1), headers=api.admin)
    assert created.status_code == 201, created.text
    assert created.json()["load_after_upload"] is True
    assert created.json()["password_env"] == "ALIGNER_ROBOT_API_TEST_PASSWORD"
    again = api.client.post("/api/v1/controllers", json=body(rws1), headers=api.admin)
    assert again.status_code == 409
    one = api.client.get("/api/v1/controllers/cell-a", headers=api.operator)
    assert one.status_code == 200 and one.json()["port"] == rws1.endpoint.port
    assert api.client.get("/api/v1/controllers/nope", headers=api.operator).status_code == 404
    listed = api.client.get("/api/v1/controllers", headers=api.operator)
    assert [c["name"] for c in listed.json()] == ["cell-a"]
    # The API only asks: the test is a gateway task, its result lands on the row.
    tested = api.client.post("/api/v1/controllers/cell-a/test", headers=api.admin)
    assert tested.status_code == 202 and tested.json()["check"]["state"] == "pending"
    [name] = gateway_consumes_checks(api)
    assert run_check(GatewayContext(GatewaySettings(**shared_settings(api))), name) == "ok"
    shown = api.client.get("/api/v1/controllers/cell-a", headers=api.operator).json()["check"]
    assert (shown["state"], shown["execution_state"]) == ("ok", "stopped")
    assert shown["checked_at"] >= shown["requested_at"]
    missing = api.client.post("/api/v1/controllers/nope/test", headers=api.admin)
    assert missing.status_code == 404
    for response in (created, listed, tested):
        assert PASSWORD not in response.text


@pytest.mark.parametrize(
    ("fields", "rule"),
    [
        ({"password_env": "ALIGNER_WEBHOOK_SECRET"}, "password_env: 'ALIGNER_WEBHOOK_SECRET'"),
        ({"username_env": "HOME"}, "username_env: 'HOME'"),
        ({"secrets_file": "/root/.aws/credentials"}, "secrets_file: '/root/.aws/credentials'"),
        ({"secrets_file": "../secrets/session"}, "secrets_file: '../secrets/session'"),
    ],
)
def test_credentials_outside_the_rules_are_a_422_naming_the_rule(
    api: Api, rws1: Rig, fields: dict[str, object], rule: str
) -> None:
    refused = api.client.post("/api/v1/controllers", json=body(rws1, **fields), headers=api.admin)
    assert refused.status_code == 422, refused.text
    assert refused.headers["content-type"] == "application/problem+json"
    problem = refused.json()
    assert problem["type"].endswith("/credential-source-refused")
    assert rule in problem["detail"] and "is refused" in problem["detail"]
    assert "ALIGNER_CREDENTIAL_" in problem["detail"]  # the setting that sets the rule
    assert api.client.get("/api/v1/controllers", headers=api.admin).json() == []


def test_a_secrets_file_in_the_credentials_directory_is_accepted(api: Api, rws1: Rig) -> None:
    created = api.client.post(
        "/api/v1/controllers",
        json=body(rws1, username_env=None, password_env=None, secrets_file="cell-a.json"),
        headers=api.admin,
    )
    assert created.status_code == 201, created.text


def test_operators_cannot_ask_for_a_connection_test(api: Api, rws1: Rig) -> None:
    assert (
        api.client.post("/api/v1/controllers", json=body(rws1), headers=api.admin).status_code
        == 201
    )
    refused = api.client.post("/api/v1/controllers/cell-a/test", headers=api.operator)
    assert refused.status_code == 403
    assert "may not ask for a controller connection test (needs admin)" in refused.json()["detail"]
    assert api.client.get("/api/v1/controllers/cell-a", headers=api.admin).json()["check"] is None


def shared_settings(api: Api) -> dict[str, object]:
    return {
        "database_url": api.settings.db_url,
        "broker_url": api.settings.broker,
        "data_dir": api.settings.data_dir,
    }


def gateway_consumes_checks(api: Api) -> list[str]:
    """Take the controller-check messages off the upload queue, as the gateway would."""
    import base64
    import json

    import redis

    client = redis.Redis.from_url(api.settings.broker)
    names = []
    while (raw := client.lpop(messages.UPLOAD_QUEUE)) is not None:
        message = json.loads(raw)
        assert message["headers"]["task"] == messages.CHECK_CONTROLLER_TASK
        names.append(json.loads(base64.b64decode(message["body"]))[0][0])
    client.close()
    return names


def test_only_admins_write_and_bad_records_are_422(api: Api, rws1: Rig) -> None:
    for headers in (api.operator, api.mes):
        assert (
            api.client.post("/api/v1/controllers", json=body(rws1), headers=headers).status_code
            == 403
        )
        assert (
            api.client.post("/api/v1/controllers/cell-a/test", headers=headers).status_code == 403
        )
    assert api.client.get("/api/v1/controllers", headers=api.mes).status_code == 403
    assert api.client.get("/api/v1/controllers").status_code == 401
    bad = [
        {"remote_dir": "$home/../../etc"},
        {"protocol": "ftp", "load_after_upload": True},
        {"rapid_task": "T-ROB1"},
        {"port": 70000},
        {"password": "plain-text"},  # credentials are never accepted in the record
    ]
    for extra in bad:
        response = api.client.post(
            "/api/v1/controllers", json=body(rws1, **extra), headers=api.admin
        )
        assert response.status_code == 422, (extra, response.text)
    assert api.client.get("/api/v1/controllers", headers=api.admin).json() == []


def test_uploads_are_visible_for_the_job_and_the_controller(
    api: Api,
    rws1: Rig,
    tmp_path: Path,
) -> None:
    assert (
        api.client.post("/api/v1/controllers", json=body(rws1), headers=api.admin).status_code
        == 201
    )
    engine = make_engine(api.settings.db_url)
    sessions = make_session_factory(engine)
    store = LocalArtifactStore(api.settings.artifacts_path)
    job = factory.built(sessions, store, controller="cell-a", modules={"JOB42": VALID_MODULE})
    rws1.controller.faults.refuse_connections = 1
    settings = GatewaySettings(
        data_dir=tmp_path / "gw", database_url=api.settings.db_url, upload_backoff_base_s=0.0
    )
    result, _ = service.send_job(
        sessions, store, settings, job.id, dispatch=Sent(), sleep=lambda s: None
    )
    engine.dispose()
    assert result == "done"
    for_job = api.client.get(f"/api/v1/jobs/{job.id}/uploads", headers=api.operator)
    assert for_job.status_code == 200
    rows = for_job.json()
    assert [(r["attempt"], r["result"], r["error_kind"]) for r in rows] == [
        (1, "retrying", "unreachable"), (2, "ok", None),
    ]  # fmt: skip
    assert rows[1]["controller"] == "cell-a" and rows[1]["remote_path"] == "$home/trim/JOB42.mod"
    assert "T_ROB1" in rows[1]["controller_answer"]
    for_controller = api.client.get("/api/v1/controllers/cell-a/uploads", headers=api.admin)
    assert [r["id"] for r in for_controller.json()] == [rows[1]["id"], rows[0]["id"]]
    assert api.client.get("/api/v1/jobs/JNOPE/uploads", headers=api.operator).status_code == 404
    # an MES key sees only its own jobs (this one was submitted by nobody)
    assert api.client.get(f"/api/v1/jobs/{job.id}/uploads", headers=api.mes).status_code == 404
    assert PASSWORD not in for_job.text + for_controller.text
