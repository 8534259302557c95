"""Queries on job events."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.common.models import JobEvent


def add(
    session: Session, job_id: str, from_state: str | None, to_state: str, reason: str, actor: str
) -> JobEvent:
    event = JobEvent(
        job_id=job_id, from_state=from_state, to_state=to_state, reason=reason, actor=actor
    )
    session.add(event)
    return event


def for_job(session: Session, job_id: str) -> list[JobEvent]:
    return list(
        session.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id))
    )
