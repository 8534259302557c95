"""What the operations team gets from a run of the embedded service (``aligner serve``: API,
compute worker, gateway worker, each a process of its own): JSON log lines with no secret in
them, every job line naming its job, order and controller, every API line its request id; and
one /metrics that counts the work of all the processes exactly.

Two real scans go through: one job's module reaches the mocked controller (FTP), the other's
controller record names a wrong password, so its one upload attempt fails.
"""

from __future__ import annotations

import json
import re
import secrets
from pathlib import Path
from typing import Any

import httpx

from tests.conftest import scan_paths
from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, start_rig
from tests.support.api import metric
from tests.support.processes import Service, service_env, wait_for, write_case

JOB_LOGGERS = ("services.worker", "services.robot_gateway", "celery.app.trace")


def test_a_run_logs_no_secret_names_its_jobs_and_counts_its_work(tmp_path: Path) -> None:
    wrong_password = "wrong-" + secrets.token_hex(8)
    webhook_secret = "whsec-" + secrets.token_hex(16)
    session_secret = "session-" + secrets.token_hex(16)
    env = service_env(
        ALIGNER_LOG_FORMAT="json",
        ALIGNER_WEBHOOK_SECRET=webhook_secret,
        ALIGNER_SESSION_SECRET=session_secret,
        ALIGNER_ROBOT_USER=USERNAME,
        ALIGNER_ROBOT_PASSWORD=PASSWORD,
        ALIGNER_ROBOT_WRONG_PASSWORD=wrong_password,
        ALIGNER_SWEEP_INTERVAL_S="0.5",
    )
    service = Service(data_dir=tmp_path / "data", log_path=tmp_path / "serve.log", env=env)
    keys = {role: service.create_key(role, f"{role}-1") for role in ("mes", "operator", "admin")}
    auth = {role: {"Authorization": f"Bearer {key}"} for role, key in keys.items()}
    scans = scan_paths()[:2]
    cases = [write_case(scan, tmp_path / f"case-{i}", seed=11 + i) for i, scan in enumerate(scans)]
    rig = start_rig("ftp", tmp_path / "controller")
    jobs: dict[str, dict[str, str]] = {}
    try:
        service.start()
        with httpx.Client(base_url=service.base_url, timeout=30) as client:
            for name, password_env in (
                ("cell-good", "ALIGNER_ROBOT_PASSWORD"),
                ("cell-bad", "ALIGNER_ROBOT_WRONG_PASSWORD"),
            ):
                record = {
                    "name": name, "protocol": "ftp", "host": rig.endpoint.host,
                    "port": rig.endpoint.port, "remote_dir": rig.remote_dir,
                    "username_env": "ALIGNER_ROBOT_USER", "password_env": password_env,
                }  # fmt: skip
                created = client.post("/api/v1/controllers", json=record, headers=auth["admin"])
                assert created.status_code == 201, created.text
            # A client that puts its key in the query string: the access line must not show it.
            client.get("/readyz", params={"api_key": keys["mes"]})
            for (model, curve), controller in zip(cases, ("cell-good", "cell-bad"), strict=True):
                request_id = f"mes-submit-{controller}"
                response = client.post(
                    "/api/v1/jobs",
                    data={"order_id": f"ORD-{controller}", "case_id": "CASE-OPS",
                          "arch": "upper", "stage": "1", "controller": controller},
                    files={"model": ("model.ply", model.read_bytes()),
                           "curve": ("curve.csv", curve.read_bytes())},
                    headers={**auth["mes"], "X-Request-ID": request_id},
                )  # fmt: skip
                assert response.status_code == 202, response.text
                assert response.headers["x-request-id"] == request_id
                job_id = response.json()["id"]
                jobs[job_id] = {"order_id": f"ORD-{controller}", "controller": controller}
            generated = client.get("/healthz").headers["x-request-id"]
            assert re.fullmatch(r"[0-9a-f]{32}", generated)
            refused = client.get("/healthz", headers={"X-Request-ID": "x" * 129})
            assert refused.headers["x-request-id"] != "x" * 129

            def finished() -> dict[str, str] | None:
                states = {}
                for job_id in jobs:
                    state = client.get(f"/api/v1/jobs/{job_id}", headers=auth["operator"])
                    states[job_id] = state.json()["state"]
                    if states[job_id] == "needs_review":  # the operator looks and releases it
                        approve = f"/api/v1/jobs/{job_id}/approve"
                        assert client.post(approve, headers=auth["operator"]).status_code == 200
                done = all(s in ("done", "failed", "cancelled") for s in states.values())
                return states if done else None

            states = wait_for(finished, 400, "both jobs to finish", step=1.0)
            assert {jobs[j]["controller"]: s for j, s in states.items()} == {  # type: ignore[attr-defined]
                "cell-good": "done",
                "cell-bad": "failed",
            }, service.log()[-4000:]

            def scrape() -> str:
                return client.get("/metrics", headers=auth["operator"]).text

            def counted() -> str | None:
                # The gateway counts a delivery just after it commits the job's state.
                scraped = scrape()
                return scraped if metric(scraped, "aligner_uploads_total") == 2 else None

            text = str(wait_for(counted, 30, "the uploads to be counted"))
    finally:
        leftovers = service.stop()
        rig.server.stop()  # type: ignore[attr-defined]
    assert leftovers == [], f"processes left running: {leftovers}"

    # --- metrics: every process's work, counted once --------------------------------------
    for stage in ("registration", "planning", "upload"):
        assert metric(text, "aligner_stage_duration_seconds_count", stage=stage) == 2, stage
    assert metric(text, "aligner_step_duration_seconds_count", stage="planning", step="path") == 2
    assert metric(text, "aligner_stage_results_total", stage="registration") == 2
    assert metric(text, "aligner_queue_wait_seconds_count", queue="compute") == 4
    assert metric(text, "aligner_queue_wait_seconds_count", queue="upload") == 2
    for controller in ("cell-good", "cell-bad"):
        labels = {"controller": controller, "protocol": "ftp"}
        assert metric(text, "aligner_upload_attempts_total", **labels) == 1, controller
    assert metric(text, "aligner_upload_failures_total", controller="cell-bad") == 1
    assert metric(text, "aligner_upload_failures_total", controller="cell-good") == 0
    assert metric(text, "aligner_upload_failures_total") == 1
    assert metric(text, "aligner_uploads_total", controller="cell-good", outcome="done") == 1
    assert metric(text, "aligner_uploads_total", controller="cell-bad", outcome="failed") == 1
    assert metric(text, "aligner_jobs", state="done") == 1
    assert metric(text, "aligner_jobs", state="failed") == 1
    assert metric(text, "aligner_broker_up") == 1
    assert metric(text, "aligner_database_up") == 1
    assert metric(text, "aligner_queue_consumers_up", queue="upload") == 1
    assert metric(text, "aligner_tasks_running") == 0
    assert metric(text, "aligner_http_requests_total", route="/api/v1/jobs", method="POST") == 2

    # --- logs: no secret anywhere, every job line names its job --------------------------
    log = service.log()
    every_key = [*keys.values(), service.key]  # and the one start() made
    known = [*every_key, *(k.split("_", 2)[2] for k in every_key), PASSWORD,
             wrong_password, webhook_secret, session_secret]  # fmt: skip
    leaked = [secret for secret in known if secret in log]
    assert leaked == [], "secrets in the logs"
    lines: list[dict[str, Any]] = []
    for line in log.splitlines():
        if line.startswith("{"):
            lines.append(json.loads(line))
    assert all({"timestamp", "level", "logger", "event"} <= line.keys() for line in lines)
    job_lines = [line for line in lines if line["logger"].startswith(JOB_LOGGERS)]
    for line in job_lines:
        assert line.get("job_id") in jobs, line
        assert {k: line.get(k) for k in ("order_id", "controller")} == jobs[line["job_id"]], line
    for job_id in jobs:
        mine = [line for line in job_lines if line["job_id"] == job_id]
        loggers = {line["logger"] for line in mine}
        assert {"services.worker.tasks", "services.robot_gateway.tasks"} <= loggers, loggers
        assert any("succeeded" in line["event"] for line in mine)  # Celery's own line
    access = [line for line in lines if line["logger"] == "uvicorn.access"]
    assert access and all(re.fullmatch(r"[A-Za-z0-9._:-]{1,128}", a["request_id"]) for a in access)
    submits = [a for a in access if a["request_id"].startswith("mes-submit-")]
    assert len(submits) == 2 and all("POST /api/v1/jobs" in a["event"] for a in submits)
    assert any(a["request_id"] == generated for a in access)
    assert any("/readyz?api_key=" in a["event"] for a in access)  # there, and masked
