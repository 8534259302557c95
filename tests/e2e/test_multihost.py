"""A rehearsal of the multi-host layout: the API, two compute workers and the robot gateway as
separate processes, each with its own data directory, sharing only PostgreSQL, Redis and an
S3 API server (moto's, on loopback, spoken to over HTTP by the production client). 14 jobs are
submitted over HTTP; one worker is killed with SIGKILL while it holds a job. Every job ends
once, the killed worker's job completes on the other, artifacts come from the bucket, and
every module reaches the mocked controller through the gateway.

The suite runs it short; ``bench/multihost.py`` runs this same test with 50 jobs (or
``ALIGNER_REHEARSAL_JOBS=N``)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select

from services.common import keys
from services.common.db import make_engine, make_session_factory
from services.common.models import (
    Artifact,
    Job,
    JobEvent,
    RegistrationRecord,
    ToolpathRecord,
    Upload,
)
from services.common.storage import blob_relpath, parse_key, s3_client
from tests.conftest import REPO_ROOT, S3_TEST_ENV, scan_paths
from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, Rig, start_rig
from tests.support.processes import (
    WorkerProcess,
    free_port,
    service_env,
    terminate,
    wait_for,
    write_case,
)

# Enough for the kill to land while both workers are busy and the survivor to take over with
# work still queued behind it; the long rehearsal sets more (the job list is read in one page).
N_JOBS = int(os.environ.get("ALIGNER_REHEARSAL_JOBS", "14"))
assert 2 <= N_JOBS <= 200, N_JOBS
ACTIVE = ("registering", "planning")
ENDED = ("done", "failed", "cancelled")


@pytest.fixture
def controller(tmp_path: Path) -> Iterator[Rig]:
    rig = start_rig("ftp", tmp_path / "controller")
    yield rig
    rig.server.stop()  # type: ignore[attr-defined]


class Process:
    """A service process of its own (its own data directory and log)."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log: Path) -> None:
        self.name, self.log_path = name, log
        with log.open("ab") as out:
            self.proc = subprocess.Popen(
                cmd, cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT
            )

    def stop(self) -> None:
        terminate(self.proc)

    def log(self) -> str:
        return f"--- {self.name}\n" + self.log_path.read_text(errors="replace")[-3000:]


def test_api_two_workers_and_the_gateway_on_separate_hosts_share_only_db_broker_and_s3(
    postgres_db: str,
    redis_db: str,
    s3_endpoint: str,
    controller: Rig,
    dental_dir: Path,
    tmp_path: Path,
) -> None:
    bucket = f"aligner-hosts-{uuid.uuid4().hex[:8]}"
    s3 = s3_client(s3_endpoint)
    s3.create_bucket(Bucket=bucket)

    def host_env(name: str, **extra: str) -> dict[str, str]:
        data_dir = tmp_path / name
        data_dir.mkdir()
        return service_env(
            ALIGNER_DATABASE_URL=postgres_db,
            ALIGNER_BROKER_URL=redis_db,
            ALIGNER_DATA_DIR=str(data_dir),
            ALIGNER_ARTIFACT_STORE=f"s3://{bucket}/factory",
            ALIGNER_S3_ENDPOINT_URL=s3_endpoint,
            # a dead worker's stage is taken over after its lease; short for the rehearsal
            ALIGNER_JOB_LEASE_S="6",
            ALIGNER_SWEEP_INTERVAL_S="1",
            ALIGNER_UPLOAD_BACKOFF_BASE_S="0.2",
            ALIGNER_ROBOT_E2E_USER=USERNAME,
            ALIGNER_ROBOT_E2E_PASSWORD=PASSWORD,
            **S3_TEST_ENV,
            **extra,
        )

    engine = make_engine(postgres_db)
    sessions = make_session_factory(engine)
    with sessions() as session:
        _, admin_key = keys.create_key(session, name="admin", role="admin")
        _, op_key = keys.create_key(session, name="op", role="operator")
        _, mes_key = keys.create_key(session, name="mes", role="mes")
    admin = {"Authorization": f"Bearer {admin_key}"}
    operator = {"Authorization": f"Bearer {op_key}"}
    mes = {"Authorization": f"Bearer {mes_key}"}
    model_path, curve_path = write_case(scan_paths()[0], tmp_path / "case")
    model, curve = model_path.read_bytes(), curve_path.read_bytes()

    port = free_port()
    started: list[Process] = []
    workers: list[WorkerProcess] = []
    try:
        api = Process(
            "api",
            [sys.executable, "-m", "uvicorn", "--factory", "services.api.main:app_from_env",
             "--host", "127.0.0.1", "--port", str(port)],
            host_env("api-host", ALIGNER_RUN_SWEEPER="true"),
            tmp_path / "api.log",
        )  # fmt: skip
        started.append(api)
        for name in ("worker-a", "worker-b"):  # all four hosts boot at once; ready below
            worker = WorkerProcess(
                host_env(name, ALIGNER_QUEUES="compute"), tmp_path / f"{name}.log"
            )
            worker.start(wait=False)
            workers.append(worker)
        gateway = Process(
            "gateway",
            [sys.executable, "-m", "aligner_cli", "gateway", "--concurrency", "2"],
            host_env("gateway-host"),
            tmp_path / "gateway.log",
        )
        started.append(gateway)
        for worker in workers:
            worker.wait_ready(90)
        wait_for(lambda: b"ready." in gateway.log_path.read_bytes(), 90, "gateway worker ready")
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

        def ready() -> bool:
            with contextlib.suppress(httpx.TransportError):
                return client.get("/readyz").status_code == 200
            return False

        wait_for(ready, 60, "API ready")
        record = {
            "name": "cell-1", "protocol": "ftp", "host": controller.endpoint.host,
            "port": controller.endpoint.port, "remote_dir": controller.remote_dir,
            "username_env": "ALIGNER_ROBOT_E2E_USER", "password_env": "ALIGNER_ROBOT_E2E_PASSWORD",
        }  # fmt: skip
        assert client.post("/api/v1/controllers", json=record, headers=admin).status_code == 201

        job_ids = []
        for k in range(N_JOBS):
            response = client.post(
                "/api/v1/jobs",
                data={"order_id": f"MH-{k:03d}", "case_id": "CASE-MH", "arch": "upper",
                      "stage": "1", "controller": "cell-1"},
                files={"model": ("model.ply", model, "application/octet-stream"),
                       "curve": ("curve.csv", curve, "text/csv")},
                headers=mes,
            )  # fmt: skip
            assert response.status_code == 202, response.text
            job_ids.append(response.json()["id"])

        def states() -> dict[str, str]:
            page = client.get("/api/v1/jobs", params={"limit": 200}, headers=operator).json()
            return {j["id"]: j["state"] for j in page["items"]}

        # Kill worker A while both workers hold a claimed stage (one each: a pool of one), so
        # the kill lands on work in progress: the one A held must finish on B. (The job list's
        # states lag by a poll; a job takes half a second.)
        def claimed() -> int:
            with sessions() as session:
                return len(session.scalars(
                    select(Job.id).where(Job.claim_token.is_not(None), Job.state.in_(ACTIVE))
                ).all())  # fmt: skip

        wait_for(lambda: claimed() >= 2, 120, "both workers holding a stage")
        workers[0].kill()
        killed_at = time.monotonic()

        deadline = time.monotonic() + 900
        while time.monotonic() < deadline:
            now = states()
            for job_id, state in now.items():
                if state == "needs_review":  # the operator looks and releases it
                    client.post(f"/api/v1/jobs/{job_id}/approve", headers=operator)
            if len(now) == N_JOBS and all(s in ENDED for s in now.values()):
                break
            time.sleep(1.0)
        logs = "\n".join([p.log() for p in started] + [w.log() for w in workers[1:]])
        assert sorted(now.values()) == ["done"] * N_JOBS, (now, logs)
        assert time.monotonic() - killed_at < 900

        with sessions() as session:
            # each job once: one registration, one path, one successful upload
            for model_cls in (RegistrationRecord, ToolpathRecord):
                per_job = session.execute(
                    select(model_cls.job_id, func.count()).group_by(model_cls.job_id)
                ).all()
                assert sorted(n for _, n in per_job) == [1] * N_JOBS, model_cls.__name__
            ok_uploads = session.execute(
                select(Upload.job_id, func.count())
                .where(Upload.result == "ok")
                .group_by(Upload.job_id)
            ).all()
            assert sorted(n for _, n in ok_uploads) == [1] * N_JOBS
            taken_over = session.scalars(
                select(JobEvent.job_id).where(JobEvent.reason.startswith("redelivered"))
            ).all()
        assert taken_over, "no job was taken over from the killed worker"

        names_on_controller = {p.name for p in controller.home_subdir.glob("*.mod")}
        objects = {o["Key"] for o in s3.list_objects_v2(Bucket=bucket, MaxKeys=1000)["Contents"]}
        for job_id in job_ids:
            job = client.get(f"/api/v1/jobs/{job_id}", headers=mes).json()
            module = next(a for a in job["artifacts"] if a["name"].endswith(".mod"))
            served = client.get(f"/api/v1/jobs/{job_id}/artifacts/{module['name']}", headers=mes)
            assert served.status_code == 200
            assert hashlib.sha256(served.content).hexdigest() == module["sha256"]
            # It lives in the bucket: its slice of the planning stage's object is what was served.
            with sessions() as session:
                row = session.scalars(
                    select(Artifact).where(
                        Artifact.job_id == job_id, Artifact.name == module["name"]
                    )
                ).one()
            where = parse_key(row.storage_key)
            object_key = f"factory/{blob_relpath(where.blob)}"
            assert object_key in objects and where.size is not None
            last = where.offset + where.size - 1
            stored = s3.get_object(
                Bucket=bucket, Key=object_key, Range=f"bytes={where.offset}-{last}"
            )
            assert stored["Body"].read() == served.content
            assert module["name"] in names_on_controller
            assert (controller.home_subdir / module["name"]).read_bytes() == served.content
        # No host kept artifacts of its own: the bucket is the one store.
        for host in ("api-host", "worker-a", "worker-b", "gateway-host"):
            assert not (tmp_path / host / "artifacts").exists(), host
        assert s3.list_multipart_uploads(Bucket=bucket).get("Uploads", []) == []
    finally:
        for proc in started:
            proc.stop()
        for worker in workers:
            worker.stop()
        engine.dispose()
