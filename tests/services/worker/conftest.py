"""A real stack for the worker tests: PostgreSQL, a private Redis (restartable), the API with
its sweep thread, and a real Celery worker process (prefork) consuming from Redis."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.support.processes import PrivateRedis, WorkerProcess, service_env, write_case

LEASE_S = 3.0


@dataclass
class Stack:
    client: TestClient
    headers: dict[str, str]
    sessions: sessionmaker[Session]
    redis: PrivateRedis
    worker: WorkerProcess
    case: tuple[Path, Path]


@pytest.fixture(scope="session")
def case_files(dental_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_case(dental_dir / "iosseg_001_upper.ply", tmp_path_factory.mktemp("case"))


@pytest.fixture
def stack(
    postgres_db: str,
    redis_url: str,
    case_files: tuple[Path, Path],
    tmp_path: Path,
) -> Iterator[Stack]:
    redis = PrivateRedis(tmp_path)
    redis.start()
    data_dir = tmp_path / "data"
    tuning = {
        "ALIGNER_JOB_LEASE_S": str(LEASE_S),
        "ALIGNER_REQUEUE_AFTER_S": "3",
        "ALIGNER_SWEEP_INTERVAL_S": "0.5",
    }
    env = service_env(
        ALIGNER_DATABASE_URL=postgres_db,
        ALIGNER_BROKER_URL=redis.url,
        ALIGNER_DATA_DIR=str(data_dir),
        **tuning,
    )
    settings = ApiSettings(
        database_url=postgres_db,
        broker_url=redis.url,
        data_dir=data_dir,
        job_lease_s=LEASE_S,
        requeue_after_s=3,
        sweep_interval_s=0.5,
        callback_allow=("127.0.0.0/8",),  # the tests' webhook receivers listen on loopback
    )
    engine = make_engine(postgres_db)
    sessions = make_session_factory(engine)
    with sessions() as session:
        _, key = keys.create_key(session, name="line-1", role="operator")
    worker = WorkerProcess(env, tmp_path / "worker.log")
    worker.start()
    try:
        with TestClient(create_app(settings), raise_server_exceptions=False) as client:
            yield Stack(
                client, {"Authorization": f"Bearer {key}"}, sessions, redis, worker, case_files
            )
    finally:
        worker.stop()
        redis.stop()
        engine.dispose()
