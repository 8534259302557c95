"""Queries on artifacts."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from services.common.models import Artifact


def get(session: Session, job_id: str, name: str) -> Artifact | None:
    return session.scalars(
        select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name)
    ).first()


def named(session: Session, job_id: str, names: Iterable[str]) -> list[Artifact]:
    """The job's artifacts of these names (those that exist)."""
    return list(
        session.scalars(
            select(Artifact).where(Artifact.job_id == job_id, Artifact.name.in_(list(names)))
        )
    )


def for_job(session: Session, job_id: str) -> list[Artifact]:
    return list(
        session.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.id))
    )


def delete_outputs(session: Session, job_id: str) -> None:
    """Drop the rows of a job's computed artifacts (the blobs stay in the store)."""
    session.execute(delete(Artifact).where(Artifact.job_id == job_id, Artifact.kind != "input"))
