"""The Celery task body: a transient failure puts the job back to ``ready`` and re-sends the
task (by name, on the upload queue, later); success and refusals send nothing."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis

from services.common import jobs
from services.common.celery_app import create_celery
from services.common.db import make_engine, make_session_factory
from services.common.storage import LocalArtifactStore
from services.robot_gateway.settings import GatewaySettings
from services.robot_gateway.tasks import GatewayContext, register_tasks, run_upload
from tests.services.common.conftest import empty_tables, migrated_postgres  # noqa: F401
from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, VALID_MODULE, start_rig
from tests.services.robot_gateway.jobflow import add_controller, make_job

REDIS_DB = 9


@pytest.fixture
def broker(redis_url: str) -> Iterator[str]:
    url = redis_url.rsplit("/", 1)[0] + f"/{REDIS_DB}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


def test_transient_failure_resends_the_task_later_and_success_does_not(
    migrated_postgres: str,  # noqa: F811
    broker: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    empty_tables(migrated_postgres)
    monkeypatch.setenv("TASK_ROBOT_USER", USERNAME)
    monkeypatch.setenv("TASK_ROBOT_PASSWORD", PASSWORD)
    settings = GatewaySettings(
        data_dir=tmp_path / "gw", database_url=migrated_postgres, broker_url=broker,
        upload_retry_attempts=1, requeue_countdown_s=45,
    )  # fmt: skip
    app = create_celery(settings)
    register_tasks(app, settings)
    assert jobs.UPLOAD_TASK in app.tasks
    ctx = GatewayContext(settings)
    rig = start_rig("rws1", tmp_path / "c")
    rig.controller.execution_state = "running"
    queue = redis.Redis.from_url(broker)
    try:
        sessions = make_session_factory(make_engine(migrated_postgres))
        store = LocalArtifactStore(settings.artifacts_path)
        add_controller(
            sessions, name="cell-a", protocol="rws1", host=rig.endpoint.host,
            port=rig.endpoint.port, remote_dir=rig.remote_dir,
            username_env="TASK_ROBOT_USER", password_env="TASK_ROBOT_PASSWORD",
        )  # fmt: skip
        job = make_job(sessions, store, controller="cell-a", modules={"JOB42": VALID_MODULE})

        assert run_upload(ctx, app, job.id) == "retry"
        [raw] = queue.lrange(jobs.UPLOAD_QUEUE, 0, -1)
        message = json.loads(raw)
        assert message["headers"]["task"] == jobs.UPLOAD_TASK
        assert message["headers"]["eta"] is not None  # countdown: later, not now
        assert json.loads(base64.b64decode(message["body"]))[0] == [job.id]

        queue.delete(jobs.UPLOAD_QUEUE)
        rig.controller.execution_state = "stopped"
        assert run_upload(ctx, app, job.id) == "done"
        assert run_upload(ctx, app, job.id) == "refused"  # redelivered: done already
        assert queue.llen(jobs.UPLOAD_QUEUE) == 0
        with sessions() as session:
            assert jobs.require_job(session, job.id).state == "done"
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
    assert jobs.UPLOAD_TASK in app.tasks
    shared = gateway_settings_from(worker_settings)
    assert isinstance(shared, GatewaySettings)
    assert (shared.db_url, shared.broker, shared.data_dir) == (
        worker_settings.db_url, worker_settings.broker, worker_settings.data_dir,
    )  # fmt: skip
    assert shared.redis_lock_url is None  # embedded: SQLite broker, so the file lock
