"""POST/GET jobs, idempotency, RFC 9457 errors for every bad input, roles, actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select, text

from services.common.celery_app import create_celery, queue_depths
from services.common.db import make_engine, make_session_factory
from services.common.models import Controller, Job
from services.common.storage import LocalArtifactStore
from services.jobs import messages, stages
from services.jobs import repository as jobs_repo
from tests.support import jobs as seed
from tests.support.api import Api, make_api

FIELDS = {"order_id": "ORD-7", "case_id": "CASE-7", "arch": "lower", "stage": "2"}


def files(model: bytes = b"ply\nfake", curve: bytes = b"0,0,0\n", model_name: str = "m.ply",
          curve_name: str = "c.csv") -> dict[str, tuple[str, bytes, str]]:  # fmt: skip
    return {
        "model": (model_name, model, "application/octet-stream"),
        "curve": (curve_name, curve, "text/csv"),
    }


def post(api: Api, headers: dict[str, str] | None = None, **fields: str):  # type: ignore[no-untyped-def]
    data = {**FIELDS, **fields}
    return api.client.post("/api/v1/jobs", data=data, files=files(), headers=headers or api.mes)


def assert_problem(response, status: int, detail_part: str) -> None:  # type: ignore[no-untyped-def]
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status and detail_part in body["detail"], body
    assert body["title"] and body["type"]


def job_count(api: Api) -> int:
    engine = make_engine(api.settings.db_url)
    with make_session_factory(engine)() as session:
        n = session.scalar(select(func.count()).select_from(Job)) or 0
    engine.dispose()
    return n


def compute_queue_length(api: Api) -> int:
    """Messages waiting on Redis over every priority list of the compute queue."""
    return queue_depths(create_celery(api.settings))[messages.COMPUTE_QUEUE]


def test_submit_returns_202_location_and_enqueues_on_redis(api: Api) -> None:
    response = post(api)
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/api/v1/jobs/{job['id']}"
    assert job["state"] == "queued" and job["progress"] == {"stage": "queued", "percent": 0.0}
    assert {a["name"] for a in job["artifacts"]} == {"input_model.ply", "input_curve.csv"}
    assert compute_queue_length(api) == 1
    got = api.client.get(job["links"]["self"], headers=api.mes)
    assert got.status_code == 200 and got.json()["id"] == job["id"]


def test_retried_submissions_return_the_same_job(api: Api) -> None:
    first = post(api, headers={**api.mes, "Idempotency-Key": "k-1"})
    again = post(api, headers={**api.mes, "Idempotency-Key": "k-1"})
    same_order_stage = post(api)
    assert first.status_code == 202
    assert again.status_code == 200 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == first.json()["id"] == same_order_stage.json()["id"]
    reused = post(api, headers={**api.mes, "Idempotency-Key": "k-1"}, stage="9")
    assert_problem(reused, 422, "Idempotency-Key was already used")
    assert job_count(api) == 1 and compute_queue_length(api) == 1


def test_another_key_cannot_replay_or_take_over_an_order(api: Api) -> None:
    first = post(api, headers={**api.mes, "Idempotency-Key": "k-1"})
    assert first.status_code == 202, first.text
    for headers in (api.mes2, {**api.mes2, "Idempotency-Key": "k-1"}):
        clash = post(api, headers=headers, case_id="CASE-OTHER")
        assert_problem(clash, 409, "submitted by another API key")
        body = clash.text
        assert first.json()["id"] not in body and "CASE-7" not in body
        assert "idempotent-replayed" not in clash.headers
    # The first key's own replay still answers its job; the other key's refusals stored nothing.
    replay = post(api)
    assert replay.status_code == 200 and replay.headers["idempotent-replayed"] == "true"
    assert replay.json()["id"] == first.json()["id"]
    assert job_count(api) == 1 and compute_queue_length(api) == 1
    assert api.client.get("/api/v1/jobs", headers=api.mes2).json()["items"] == []
    # Another order stage of the same case is the second key's own job.
    other_stage = post(api, headers=api.mes2, stage="3")
    assert other_stage.status_code == 202 and job_count(api) == 2


def test_missing_fields_are_422_problems_naming_them(api: Api) -> None:
    response = api.client.post(
        "/api/v1/jobs", data={"order_id": "O1"}, files={"model": ("m.ply", b"x")}, headers=api.mes
    )
    assert_problem(response, 422, "curve: field required")
    for field in ("case_id", "arch", "stage"):
        assert field in response.json()["detail"]
    assert job_count(api) == 0


def test_bad_field_values_are_422(api: Api) -> None:
    assert_problem(post(api, arch="middle"), 422, "arch")
    assert_problem(post(api, stage="-1"), 422, "stage")
    assert_problem(post(api, callback_url="ftp://x"), 422, "callback_url")
    assert job_count(api) == 0


def test_a_callback_url_to_an_internal_address_is_a_422_naming_the_rule(api: Api) -> None:
    for url, rule in (
        ("http://127.0.0.1:8000/hook", "loopback"),
        ("http://[::1]/hook", "loopback"),
        ("http://0.0.0.0/", "unspecified"),
        ("http://2130706433/", "loopback"),
        ("http://127.1/", "loopback"),
        ("http://[::ffff:127.0.0.1]/", "loopback"),
        ("http://169.254.169.254/latest/meta-data/", "link-local"),
        ("http://10.0.0.7/", "private"),
        ("http://172.16.4.4/", "private"),
        ("http://192.168.0.10/", "private"),
        ("http://[fd00::1]/", "private"),
        ("ftp://mes.example.com/hook", "scheme"),
    ):
        response = post(api, callback_url=url)
        assert_problem(response, 422, f"callback_url refused ({rule})")
        problem = response.json()
        assert problem["type"].endswith("/callback-url-refused")
        assert [(e["field"], e["type"]) for e in problem["errors"]] == [("callback_url", rule)]
    assert job_count(api) == 0
    # A public address is accepted (nothing is sent before the job ends).
    assert post(api, callback_url="https://93.184.216.34/hooks/aligner").status_code == 202


def test_the_allow_list_admits_the_factory_mes_on_its_network(
    postgres_db: str, redis_db: str, tmp_path: Path
) -> None:
    for api in make_api(postgres_db, redis_db, tmp_path, callback_allow="10.20.0.0/16,127.0.0.1"):
        assert post(api, callback_url="http://10.20.1.5:8080/hook").status_code == 202
        assert post(api, callback_url="http://127.0.0.1/", stage="3").status_code == 202
        assert_problem(
            post(api, callback_url="http://10.21.0.1/", stage="4"), 422, "refused (private)"
        )


def test_wrong_file_types_are_415(api: Api) -> None:
    response = api.client.post(
        "/api/v1/jobs", data=FIELDS, files=files(model_name="scan.docx"), headers=api.mes
    )
    assert_problem(response, 415, "model file 'scan.docx' must be one of")
    response = api.client.post(
        "/api/v1/jobs", data=FIELDS, files=files(curve_name="line.exe"), headers=api.mes
    )
    assert_problem(response, 415, "curve file 'line.exe'")
    assert job_count(api) == 0


def test_empty_and_oversize_files_are_refused(api: Api) -> None:
    response = api.client.post("/api/v1/jobs", data=FIELDS, files=files(model=b""), headers=api.mes)
    assert_problem(response, 422, "model file is empty")
    big = b"0" * (api.settings.max_upload_bytes + 1)
    response = api.client.post("/api/v1/jobs", data=FIELDS, files=files(model=big), headers=api.mes)
    assert_problem(response, 413, "larger than the limit of 64000 bytes")
    huge = b"0" * (2 * api.settings.max_upload_bytes + 1024 * 1024 + 1)
    response = api.client.post(
        "/api/v1/jobs", data=FIELDS, files=files(model=huge), headers=api.mes
    )
    assert_problem(response, 413, "request body is larger than the limit")
    assert job_count(api) == 0


def test_unknown_cell_or_controller_is_422(api: Api) -> None:
    assert_problem(post(api, cell="nope"), 422, "unknown cell 'nope'")
    assert_problem(post(api, controller="robot9"), 422, "unknown controller 'robot9'")
    assert job_count(api) == 0


def test_auth_is_required_and_roles_are_enforced(api: Api) -> None:
    assert_problem(api.client.get("/api/v1/jobs"), 401, "API key is required")
    assert_problem(
        api.client.get("/api/v1/jobs", headers={"X-API-Key": "alk_000000000000_" + "x" * 43}),
        401,
        "not valid",
    )
    job = post(api).json()
    # X-API-Key works too; a `mes` key may not act on jobs and sees only its own.
    key = api.mes["Authorization"].split()[1]
    assert (
        api.client.get(f"/api/v1/jobs/{job['id']}", headers={"X-API-Key": key}).status_code == 200
    )
    assert_problem(
        api.client.post(f"/api/v1/jobs/{job['id']}/cancel", headers=api.mes), 403, "role 'mes'"
    )
    assert_problem(api.client.get(f"/api/v1/jobs/{job['id']}", headers=api.mes2), 404, "no job")
    assert api.client.get("/api/v1/jobs", headers=api.mes2).json()["items"] == []
    assert len(api.client.get("/api/v1/jobs", headers=api.operator).json()["items"]) == 1


def test_list_filters_and_cursor_pagination(api: Api) -> None:
    ids = [post(api, order_id=f"ORD-{i}", case_id="C" + str(i % 2)).json()["id"] for i in range(5)]
    seen: list[str] = []
    cursor = None
    while True:
        params: dict[str, str | int] = {"limit": 2}
        if cursor:
            params["cursor"] = cursor
        page = api.client.get("/api/v1/jobs", params=params, headers=api.operator).json()
        seen += [j["id"] for j in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == list(reversed(ids))
    by_case = api.client.get("/api/v1/jobs", params={"case_id": "C1"}, headers=api.operator)
    assert len(by_case.json()["items"]) == 2
    states = api.client.get(
        "/api/v1/jobs", params=[("state", "queued"), ("state", "failed")], headers=api.operator
    )
    assert len(states.json()["items"]) == 5
    none = api.client.get("/api/v1/jobs", params={"state": "done"}, headers=api.operator)
    assert none.json()["items"] == []
    future = api.client.get(
        "/api/v1/jobs", params={"created_from": "2999-01-01T00:00:00Z"}, headers=api.operator
    )
    assert future.json()["items"] == []
    assert_problem(
        api.client.get("/api/v1/jobs", params={"cursor": "garbage"}, headers=api.operator),
        422,
        "cursor",
    )
    assert_problem(
        api.client.get("/api/v1/jobs", params={"state": "bogus"}, headers=api.operator),
        422,
        "state",
    )


def test_events_artifacts_with_etag_and_actions(api: Api) -> None:
    job = post(api).json()
    events = api.client.get(f"/api/v1/jobs/{job['id']}/events", headers=api.mes).json()
    assert [(e["from_state"], e["to_state"], e["actor"]) for e in events] == [
        (None, "queued", "mes:mes")
    ]
    url = f"/api/v1/jobs/{job['id']}/artifacts/input_model.ply"
    first = api.client.get(url, headers=api.mes)
    assert first.status_code == 200 and first.content == b"ply\nfake"
    etag = first.headers["etag"]
    assert api.client.get(url, headers={**api.mes, "If-None-Match": etag}).status_code == 304
    assert_problem(
        api.client.get(f"/api/v1/jobs/{job['id']}/artifacts/nope.mod", headers=api.mes),
        404,
        "no artifact 'nope.mod'",
    )
    assert_problem(
        api.client.post(f"/api/v1/jobs/{job['id']}/approve", headers=api.operator),
        409,
        "cannot go from queued to ready",
    )
    assert_problem(api.client.post("/api/v1/jobs/JNOPE/retry", headers=api.operator), 404, "JNOPE")
    cancelled = api.client.post(f"/api/v1/jobs/{job['id']}/cancel", headers=api.operator)
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    retried = api.client.post(f"/api/v1/jobs/{job['id']}/retry", headers=api.operator)
    assert retried.json()["state"] == "queued"
    assert compute_queue_length(api) == 2
    history = api.client.get(f"/api/v1/jobs/{job['id']}/events", headers=api.operator).json()
    assert [e["to_state"] for e in history] == ["queued", "cancelled", "queued"]
    assert history[1]["actor"] == "operator:op"


def test_submission_naming_a_registered_controller_is_accepted(api: Api) -> None:
    engine = make_engine(api.settings.db_url)
    with make_session_factory(engine)() as session:
        session.add(Controller(name="cell-a", host="127.0.0.1", port=2121, protocol="ftp"))
        session.commit()
    engine.dispose()
    response = post(api, controller="cell-a")
    assert response.status_code == 202 and response.json()["controller"] == "cell-a"
    assert messages.UPLOAD_QUEUE == "upload"


def test_rest_has_every_operator_action_of_the_table_including_reupload(api: Api) -> None:
    from services.jobs.actions import ACTIONS

    paths = api.client.get("/openapi.json").json()["paths"]
    for name in ACTIONS:
        assert f"/api/v1/jobs/{{job_id}}/{name}" in paths
    job_id = api.client.post("/api/v1/jobs", data=FIELDS, files=files(), headers=api.mes).json()[
        "id"
    ]
    # A queued job cannot be approved or uploaded again: the table's rule, 409 naming it.
    for name in ("approve", "reupload"):
        refused = api.client.post(f"/api/v1/jobs/{job_id}/{name}", headers=api.operator)
        assert_problem(refused, 409, "cannot go from queued")
    assert api.client.post(f"/api/v1/jobs/{job_id}/reupload", headers=api.mes).status_code == 403


def test_rest_reupload_of_a_done_job_queues_its_upload_with_the_job_priority(api: Api) -> None:
    from services.common.db import make_engine, make_session_factory
    from services.common.storage import LocalArtifactStore
    from services.jobs import transfers
    from tests.support import jobs as factory

    engine = make_engine(api.settings.db_url)
    sessions = make_session_factory(engine)
    store = LocalArtifactStore(api.settings.artifacts_path)
    factory.add_controller(sessions, "cell1")
    job = factory.built(sessions, store, controller="cell1")
    with sessions() as session:
        transfers.mark_upload_started(session, job.id, lease_s=60)
        transfers.mark_upload_finished(session, job.id, True, None)
    engine.dispose()
    again = api.client.post(f"/api/v1/jobs/{job.id}/reupload", headers=api.operator)
    assert again.status_code == 200, again.text
    assert again.json()["state"] == "ready"
    depths = queue_depths(create_celery(api.settings))
    assert depths[messages.UPLOAD_QUEUE] == 1
    events = api.client.get(f"/api/v1/jobs/{job.id}/events", headers=api.operator).json()
    assert events[-1]["reason"] == "re-upload requested"
    assert events[-1]["actor"] == "operator:op"


@pytest.mark.parametrize("value", ["1_0", " 10", "10 ", "+10", "10.0", "1e1", "١٠", "0x0A"])
def test_integers_are_written_with_the_digits_0_to_9_only(api: Api, value: str) -> None:
    # Python's int() and pydantic's lax mode read most of these as 10: a stage number must be
    # the one the MES wrote, and a page size too.
    assert_problem(post(api, stage=value), 422, "stage: Value error, must be a whole number")
    listed = api.client.get("/api/v1/jobs", params={"limit": value}, headers=api.mes)
    assert_problem(listed, 422, "limit: Value error, must be a whole number")
    assert job_count(api) == 0


def test_strict_integers_still_read_plain_decimals(api: Api) -> None:
    for value in ("0_1", " 1", "+1", "1.0", "١"):
        assert_problem(post(api, priority=value), 422, "priority: Value error, must be a whole")
    job = post(api, stage="010", priority="0").json()
    assert (job["stage"], job["priority"]) == (10, 0)  # leading zeros are still decimal


def test_a_submitted_curve_is_served_back_as_an_opaque_attachment(api: Api) -> None:
    # A spreadsheet runs cells that start with = + - @ as formulas.
    formula = b'=HYPERLINK("http://attacker.invalid/x","open"),+1,-2\n@SUM(A1:A9),2,3\n'
    job = api.client.post(
        "/api/v1/jobs", data=FIELDS, files=files(curve=formula), headers=api.mes
    ).json()
    got = api.client.get(f"/api/v1/jobs/{job['id']}/artifacts/input_curve.csv", headers=api.mes)
    assert got.status_code == 200 and got.content == formula
    assert got.headers["content-type"] == "application/octet-stream"
    disposition = f'attachment; filename="{job["id"]}_input_curve.csv"'
    assert got.headers["content-disposition"] == disposition
    assert got.headers["x-content-type-options"] == "nosniff"


def test_large_per_point_data_stays_out_of_the_job_rows(api: Api) -> None:
    """A registration of a 100,000-point curve: its rows stay small (the per-point result is
    an artifact) and reading the job reads only them."""
    job_id = post(api).json()["id"]
    engine = make_engine(api.settings.db_url)
    sessions = make_session_factory(engine)
    store = LocalArtifactStore(api.settings.artifacts_path)
    curve = np.random.default_rng(3).normal(0.0, 20.0, (100_000, 3)).tolist()
    seed.register(sessions, store, job_id, seed.outcome(curve=curve))
    outliers = list(range(0, 100_000, 2))  # the planner's per-point list of dropped points
    seed.plan(sessions, store, job_id, summary={"cycle_time_s": 41.5, "outlier_indices": outliers})
    with engine.connect() as conn:
        row_bytes = {
            table: conn.scalar(
                text(f"SELECT pg_column_size(t.*) FROM {table} t WHERE {column} = :id"),
                {"id": job_id},
            )
            for table, column in (
                ("jobs", "id"),
                ("registration_results", "job_id"),
                ("toolpath_summaries", "job_id"),
            )
        }
    assert max(row_bytes.values()) < 2_000, row_bytes
    got = api.client.get(f"/api/v1/jobs/{job_id}", headers=api.mes)
    assert got.status_code == 200 and len(got.content) < 8_000
    assert got.json()["registration"]["scores"]["mean_mm"] == 0.042
    assert got.json()["toolpath"]["summary"] == {"cycle_time_s": 41.5, "n_outliers": 50_000}
    whole = next(a for a in got.json()["artifacts"] if a["name"] == "registration.json")
    result = api.client.get(whole["url"], headers=api.mes).json()
    assert result["registered_curve"] == curve  # every point, exactly
    with sessions() as session:  # what the plan stage reads back
        job = jobs_repo.require(session, job_id)
        assert stages.registration_result(session, store, job)["registered_curve"] == curve
    engine.dispose()
