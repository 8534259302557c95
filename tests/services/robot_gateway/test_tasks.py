"""The Celery task body: a transient failure puts the job back to ``ready`` and re-sends the
task (by name, on the upload queue, later); success and refusals send nothing."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import pytest
import redis

from services.common.celery_app import create_celery
from services.common.db import make_engine, make_session_factory
from services.common.storage import LocalArtifactStore
from services.jobs import messages
from services.jobs import repository as jobs_repo
from services.robot_gateway.settings import GatewaySettings
from services.robot_gateway.tasks import GatewayContext, register_tasks, run_upload
from tests.services.robot_gateway.conftest import (
    PASSWORD,
    USERNAME,
    VALID_MODULE,
    add_gateway_controller,
    start_rig,
)
from tests.support import jobs as factory


def test_transient_failure_resends_the_task_later_with_the_job_priority(
    postgres_db: str,
    redis_db: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    broker = redis_db
    monkeypatch.setenv("ALIGNER_ROBOT_TASK_USER", USERNAME)
    monkeypatch.setenv("ALIGNER_ROBOT_TASK_PASSWORD", PASSWORD)
    settings = GatewaySettings(
        data_dir=tmp_path / "gw", database_url=postgres_db, broker_url=broker,
        upload_retry_attempts=1, requeue_countdown_s=45,
    )  # fmt: skip
    app = create_celery(settings)
    register_tasks(app, settings)
    assert messages.UPLOAD_TASK in app.tasks
    ctx = GatewayContext(settings)
    rig = start_rig("rws1", tmp_path / "c")
    rig.controller.execution_state = "running"
    queue = redis.Redis.from_url(broker)
    try:
        sessions = make_session_factory(make_engine(postgres_db))
        store = LocalArtifactStore(settings.artifacts_path)
        add_gateway_controller(
            sessions, name="cell-a", protocol="rws1", host=rig.endpoint.host,
            port=rig.endpoint.port, remote_dir=rig.remote_dir,
            username_env="ALIGNER_ROBOT_TASK_USER", password_env="ALIGNER_ROBOT_TASK_PASSWORD",
        )  # fmt: skip
        job = factory.built(sessions, store, controller="cell-a", modules={"JOB42": VALID_MODULE})

        assert run_upload(ctx, app, job.id) == "retry"
        # The job's priority (5): kombu's list of that level.
        upload_5 = f"{messages.UPLOAD_QUEUE}:5"
        assert queue.llen(messages.UPLOAD_QUEUE) == 0
        [raw] = queue.lrange(upload_5, 0, -1)
        message = json.loads(raw)
        assert message["headers"]["task"] == messages.UPLOAD_TASK
        assert message["headers"]["eta"] is not None  # countdown: later, not now
        assert message["properties"]["priority"] == 5  # the job's, like every message of it
        assert json.loads(base64.b64decode(message["body"]))[0] == [job.id]

        queue.delete(upload_5)
        rig.controller.execution_state = "stopped"
        assert run_upload(ctx, app, job.id) == "done"
        assert run_upload(ctx, app, job.id) == "refused"  # redelivered: done already
        assert queue.llen(upload_5) == queue.llen(messages.UPLOAD_QUEUE) == 0
        with sessions() as session:
            assert jobs_repo.require(session, job.id).state == "done"
    finally:
        queue.close()
        rig.server.stop()  # type: ignore[attr-defined]


def test_the_embedded_worker_registers_the_upload_task_with_its_own_settings(
    tmp_path: Path,
) -> None:
    from services.robot_gateway.settings import gateway_settings_from
    from services.worker.settings import WorkerSettings

    worker_settings = WorkerSettings(data_dir=tmp_path / "data", queues="compute,upload")
    app = create_celery(worker_settings)
    register_tasks(app, worker_settings)
    assert messages.UPLOAD_TASK in app.tasks
    shared = gateway_settings_from(worker_settings)
    assert isinstance(shared, GatewaySettings)
    assert (shared.db_url, shared.broker, shared.data_dir) == (
        worker_settings.db_url, worker_settings.broker, worker_settings.data_dir,
    )  # fmt: skip
    assert shared.redis_lock_url is None  # embedded: SQLite broker, so the file lock
