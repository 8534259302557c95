"""Queries on jobs."""

from __future__ import annotations

import base64
import datetime as dt
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.orm import Session

from services.common.models import Job


def get(session: Session, job_id: str, *, for_update: bool = False) -> Job | None:
    stmt = select(Job).where(Job.id == job_id)
    if for_update:
        stmt = stmt.with_for_update()
    return session.scalars(stmt).first()


def by_idempotency_key(session: Session, submitted_by: str | None, key: str) -> Job | None:
    return session.scalars(
        select(Job).where(Job.submitted_by == submitted_by, Job.idempotency_key == key)
    ).first()


def by_order_stage(session: Session, order_id: str, stage: int, arch: str) -> Job | None:
    return session.scalars(
        select(Job).where(Job.order_id == order_id, Job.stage == stage, Job.arch == arch)
    ).first()


@dataclass(frozen=True)
class JobFilter:
    states: Sequence[str] = ()
    order_id: str | None = None
    case_id: str | None = None
    controller: str | None = None
    created_from: dt.datetime | None = None
    created_to: dt.datetime | None = None
    submitted_by: str | None = None  # set for `mes` keys: they read their own jobs only
    extra: dict[str, str] = field(default_factory=dict)


class Positioned(Protocol):
    """Anything with a job's place in the newest-first order (a Job, a dashboard row)."""

    @property
    def created_at(self) -> dt.datetime: ...

    @property
    def id(self) -> str: ...


def encode_cursor(job: Positioned) -> str:
    raw = json.dumps([job.created_at.isoformat(), job.id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[dt.datetime, str]:
    """Raises ValueError on a cursor this service did not make."""
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        created, job_id = json.loads(base64.urlsafe_b64decode(padded.encode()))
        when = dt.datetime.fromisoformat(created)
    except (ValueError, TypeError) as exc:
        raise ValueError("cursor is not one this service returned") from exc
    if when.tzinfo is None or not isinstance(job_id, str):
        raise ValueError("cursor is not one this service returned")
    return when, job_id


def list_page(
    session: Session, flt: JobFilter, *, limit: int, cursor: str | None
) -> tuple[list[Job], str | None]:
    """Newest first, keyset-paginated on (created_at, id)."""
    stmt = select(Job)
    if flt.states:
        stmt = stmt.where(Job.state.in_(list(flt.states)))
    if flt.order_id is not None:
        stmt = stmt.where(Job.order_id == flt.order_id)
    if flt.case_id is not None:
        stmt = stmt.where(Job.case_id == flt.case_id)
    if flt.controller is not None:
        stmt = stmt.where(Job.controller == flt.controller)
    if flt.created_from is not None:
        stmt = stmt.where(Job.created_at >= flt.created_from)
    if flt.created_to is not None:
        stmt = stmt.where(Job.created_at < flt.created_to)
    if flt.submitted_by is not None:
        stmt = stmt.where(Job.submitted_by == flt.submitted_by)
    if cursor:
        when, job_id = decode_cursor(cursor)
        stmt = stmt.where(or_(Job.created_at < when, and_(Job.created_at == when, Job.id < job_id)))
    rows = list(
        session.scalars(stmt.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit + 1))
    )
    next_cursor = encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    return rows[:limit], next_cursor


def count_by_state(session: Session) -> dict[str, int]:
    return dict(session.execute(select(Job.state, func.count()).group_by(Job.state)).all())


def try_claim(
    session: Session,
    job_id: str,
    *,
    from_state: str,
    to_state: str,
    token: str,
    now: dt.datetime,
    lease_until: dt.datetime,
) -> bool:
    """Atomically take a stage: the job is in ``from_state`` not yet claimed, or claimed by a
    worker whose lease expired. True when this call won."""
    result = session.execute(
        update(Job)
        .where(
            Job.id == job_id,
            Job.state == from_state,
            or_(Job.claim_token.is_(None), Job.lease_expires_at < now),
        )
        .values(
            state=to_state,
            claim_token=token,
            lease_expires_at=lease_until,
            attempts=Job.attempts + 1,
            updated_at=now,
        )
        .execution_options(synchronize_session=False)
    )
    return result.rowcount == 1  # type: ignore[attr-defined]


def extend_lease(session: Session, job_id: str, token: str, lease_until: dt.datetime) -> bool:
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.claim_token == token)
        .values(lease_expires_at=lease_until)
        .execution_options(synchronize_session=False)
    )
    return result.rowcount == 1  # type: ignore[attr-defined]


def set_progress(session: Session, job_id: str, token: str, stage: str, pct: float) -> bool:
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.claim_token == token)
        .values(progress_stage=stage, progress_pct=pct)
        .execution_options(synchronize_session=False)
    )
    return result.rowcount == 1  # type: ignore[attr-defined]


def stale(session: Session, *, now: dt.datetime, enqueued_before: dt.datetime) -> list[Job]:
    """Jobs whose next step may have been lost by the broker: still `queued` long after their
    last enqueue, or in a running stage whose worker's lease expired."""
    return list(
        session.scalars(
            select(Job).where(
                or_(
                    and_(Job.state == "queued", Job.enqueued_at < enqueued_before),
                    and_(
                        Job.state.in_(["registering", "planning"]),
                        or_(Job.lease_expires_at < now, Job.claim_token.is_(None)),
                        Job.enqueued_at < enqueued_before,
                    ),
                )
            )
        )
    )
