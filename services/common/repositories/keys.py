"""Queries on API keys."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import delete, or_, select, update
from sqlalchemy.orm import Session

from services.common.models import ApiKey, DashboardSession


def get(session: Session, key_id: str) -> ApiKey | None:
    return session.get(ApiKey, key_id)


def all_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at)))


def mark_used(
    session: Session, key_id: str, now: dt.datetime, *, unless_since: dt.datetime
) -> None:
    """Set last_used_at unless another request set it after ``unless_since`` (one write a
    window even when several processes see the key at once)."""
    session.execute(
        update(ApiKey)
        .where(
            ApiKey.id == key_id,
            or_(ApiKey.last_used_at.is_(None), ApiKey.last_used_at < unless_since),
        )
        .values(last_used_at=now)
    )


def dashboard_session(session: Session, session_id: str) -> DashboardSession | None:
    return session.get(DashboardSession, session_id)


def delete_expired_sessions(session: Session, now: dt.datetime) -> None:
    session.execute(delete(DashboardSession).where(DashboardSession.expires_at < now))
