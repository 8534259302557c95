"""What a worker process (compute or gateway) opens once: database engine, sessions, store."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.common import logs
from services.common.db import make_engine, make_session_factory
from services.common.settings import BaseServiceSettings
from services.common.storage import ArtifactStore, open_store
from services.jobs import repository as jobs_repo


@dataclass
class ServiceContext:
    """Created lazily in each worker process (after the fork), so no connection crosses it."""

    settings: BaseServiceSettings

    @cached_property
    def engine(self) -> Engine:
        return make_engine(self.settings.db_url)

    @cached_property
    def sessions(self) -> sessionmaker[Session]:
        return make_session_factory(self.engine)

    @cached_property
    def store(self) -> ArtifactStore:
        return open_store(self.settings)

    def bind_job(self, job_id: str) -> None:
        """``job_id``, ``order_id`` and ``controller`` on every line this task logs (Celery's
        task signals clear them when the task ends)."""
        fields: dict[str, str | None] = {"job_id": job_id}
        try:
            with self.sessions() as session:
                fields.update(jobs_repo.log_context(session, job_id))
        except SQLAlchemyError:
            pass  # the task's own first query meets the outage and handles it
        logs.bind(**fields)
