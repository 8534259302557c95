"""Queries on upload attempt records (robot gateway)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.common.models import Upload


def for_job(session: Session, job_id: str) -> list[Upload]:
    return list(session.scalars(select(Upload).where(Upload.job_id == job_id).order_by(Upload.id)))


def for_controller(session: Session, controller_id: int, limit: int = 100) -> list[Upload]:
    return list(
        session.scalars(
            select(Upload)
            .where(Upload.controller_id == controller_id)
            .order_by(Upload.id.desc())
            .limit(limit)
        )
    )


def ok_remote_paths(session: Session, controller_id: int) -> list[str]:
    """Distinct remote paths of this controller's successful uploads."""
    return [
        path
        for path in session.scalars(
            select(Upload.remote_path)
            .where(Upload.controller_id == controller_id, Upload.result == "ok")
            .distinct()
        )
        if path
    ]
