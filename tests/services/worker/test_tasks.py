"""The compute tasks' own rules, on SQLite and PostgreSQL without a broker: how often progress
is written, and what happens when planning straight after a registration meets a database
error."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from services.common.storage import LocalArtifactStore
from services.jobs import messages, stages
from services.jobs import repository as jobs_repo
from services.worker import tasks
from tests.support import jobs as factory
from tests.support.fixtures import Sent


def _context(sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent) -> Any:
    settings = SimpleNamespace(progress_interval_s=0.2, job_lease_s=30.0)
    return SimpleNamespace(sessions=sessions, store=store, dispatch=sent, settings=settings)


def _progress(sessions: sessionmaker[Session], job_id: str) -> tuple[str | None, float]:
    with sessions() as session:
        job = jobs_repo.require(session, job_id)
        return job.progress_stage, job.progress_pct


def test_progress_is_written_once_an_interval_has_passed_and_not_before(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job_id = factory.submit(sessions, store, dispatch=sent)
    claim = factory.claim(sessions, job_id, "register")
    lease = SimpleNamespace(lost=threading.Event())
    progress = tasks._progress_writer(_context(sessions, store, sent), claim, lease, 0.0, 70.0)  # type: ignore[arg-type]
    before = _progress(sessions, job_id)
    progress("prepare", 1.0)  # a stage's end within the first interval: not written
    assert _progress(sessions, job_id) == before
    time.sleep(0.25)
    progress("search", 0.5)
    assert _progress(sessions, job_id) == ("search", 35.0)
    progress("search", 1.0)
    assert _progress(sessions, job_id) == ("search", 35.0)


def test_planning_after_a_registration_hands_the_stage_back_on_a_database_error(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    sent: Sent,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    job_id = factory.submit(sessions, store, dispatch=sent)
    won = factory.claim(sessions, job_id, "register")
    with sessions() as session:
        job = stages.record_registration(
            session, store, won, factory.outcome(), [], elapsed_s=1, dispatch=sent, plan_lease_s=30
        )
    assert job is not None
    handed = stages.plan_claim(job)
    assert handed is not None
    sent.clear()

    def database_gone(*_: object) -> tuple[Path, Path]:
        raise OperationalError("SELECT", {}, Exception("server closed the connection"))

    monkeypatch.setattr(tasks, "_input_files", database_gone)
    ctx = _context(sessions, store, sent)
    assert tasks._plan(ctx, None, handed, registered=object(), handed=job) == "enqueued"  # type: ignore[arg-type]
    # Given back and queued: the plan task takes it at once (a retry of the registration's
    # task would find the job planning and do nothing).
    assert sent == [(messages.PLAN_TASK, job_id, "compute")]
    with sessions() as session:
        again = jobs_repo.require(session, job_id)
        assert again.state == "planning" and again.claim_token is None
    assert factory.claim(sessions, job_id, "plan").attempt == 2
