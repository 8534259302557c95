"""Job queries (no commits: the domain functions commit). REST and the dashboard read jobs
through the same filter (:class:`JobFilter`, :func:`where`), the same keyset pagination on
``(created_at, id)`` newest first (:func:`keyset_page`; index ``ix_jobs_created_at_id``, with
states ``ix_jobs_state_created_at``) and the same time parser (:func:`parse_time`).
"""

from __future__ import annotations

import base64
import datetime as dt
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, TypeVarTuple

from sqlalchemy import ColumnElement, Row, Select, and_, func, or_, select, update
from sqlalchemy.orm import Session

from services.common.models import Job
from services.jobs.states import STATES, JobNotFoundError

_Columns = TypeVarTuple("_Columns")
T = TypeVar("T")


class FilterError(ValueError):
    """A filter value that cannot be used (named in the message)."""


def get(session: Session, job_id: str, *, for_update: bool = False) -> Job | None:
    stmt = select(Job).where(Job.id == job_id)
    if for_update:
        stmt = stmt.with_for_update()
    return session.scalars(stmt).first()


def log_context(session: Session, job_id: str) -> dict[str, str | None]:
    """What every log line about the job carries besides its id."""
    row = session.execute(select(Job.order_id, Job.controller).where(Job.id == job_id)).first()
    if row is None:
        return {}
    return {"order_id": row.order_id, "controller": row.controller}


def visible(session: Session, job_id: str, submitted_by: str | None) -> Job | None:
    """The job as a reader may see it: ``submitted_by`` set (an MES key) sees only the jobs it
    submitted; None sees every job."""
    job = get(session, job_id)
    if job is None or (submitted_by is not None and job.submitted_by != submitted_by):
        return None
    return job


def by_idempotency_key(session: Session, submitted_by: str | None, key: str) -> Job | None:
    return session.scalars(
        select(Job).where(Job.submitted_by == submitted_by, Job.idempotency_key == key)
    ).first()


def by_order_stage(session: Session, order_id: str, stage: int, arch: str) -> Job | None:
    return session.scalars(
        select(Job).where(Job.order_id == order_id, Job.stage == stage, Job.arch == arch)
    ).first()


# --- one filter ----------------------------------------------------------------------------

# Failure kinds a list can filter on (the worker sets them), with their labels.
ERROR_KINDS = {"robot_reach": "arm cannot run the path", "path_planning": "no safe path"}


def parse_time(value: str | None, name: str) -> dt.datetime | None:
    """An ISO 8601 / RFC 3339 date-time (or a form's ``datetime-local``), read as UTC when it
    has no offset. Raises FilterError naming ``name``."""
    if value is None or not value.strip():
        return None
    try:
        when = dt.datetime.fromisoformat(value.strip())
    except ValueError:
        raise FilterError(f"{name}: {value!r} is not a date and time (YYYY-MM-DDTHH:MM)") from None
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def _local(when: dt.datetime) -> str:
    return when.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M")


@dataclass(frozen=True)
class JobFilter:
    """Which jobs a list shows. ``submitted_by`` is set for MES keys (they read their own jobs
    only); ``text`` is a substring of the ids, the controller or the failure reason."""

    states: tuple[str, ...] = ()
    order_id: str | None = None
    case_id: str | None = None
    controller: str | None = None
    created_from: dt.datetime | None = None
    created_to: dt.datetime | None = None
    text: str | None = None
    submitted_by: str | None = None
    error_kind: str | None = None  # e.g. "robot_reach": jobs the cell's arm cannot run

    @classmethod
    def of(
        cls,
        states: Sequence[str] = (),
        *,
        order_id: str | None = None,
        case_id: str | None = None,
        controller: str | None = None,
        created_from: str | None = None,
        created_to: str | None = None,
        text: str | None = None,
        submitted_by: str | None = None,
        error_kind: str | None = None,
        from_name: str = "created_from",
        to_name: str = "created_to",
    ) -> JobFilter:
        """The filter of raw query values. Raises FilterError naming the bad value."""
        unknown = [s for s in states if s not in STATES]
        if unknown:
            raise FilterError(f"unknown state {unknown[0]!r} (one of {', '.join(STATES)})")
        if error_kind and error_kind.strip() not in ERROR_KINDS:
            raise FilterError(
                f"unknown failure kind {error_kind!r} (one of {', '.join(ERROR_KINDS)})"
            )

        def clean(value: str | None) -> str | None:
            return value.strip() or None if value is not None else None

        flt = cls(
            states=tuple(dict.fromkeys(states)),
            order_id=clean(order_id),
            case_id=clean(case_id),
            controller=clean(controller),
            created_from=parse_time(created_from, from_name),
            created_to=parse_time(created_to, to_name),
            text=clean(text),
            submitted_by=submitted_by,
            error_kind=clean(error_kind),
        )
        if flt.created_from and flt.created_to and flt.created_from >= flt.created_to:
            raise FilterError(f"the '{from_name}' time must be before the '{to_name}' time")
        return flt

    def query_items(self) -> list[tuple[str, str]]:
        """The dashboard URL query of this filter (times as a ``datetime-local`` value)."""
        items = [("state", s) for s in self.states]
        for name in ("order_id", "case_id", "controller"):
            value = getattr(self, name)
            if value:
                items.append((name, value))
        if self.created_from is not None:
            items.append(("created_from", _local(self.created_from)))
        if self.created_to is not None:
            items.append(("created_to", _local(self.created_to)))
        if self.text:
            items.append(("q", self.text))
        if self.error_kind:
            items.append(("error_kind", self.error_kind))
        return items


def where(stmt: Select[*_Columns], flt: JobFilter) -> Select[*_Columns]:
    """``stmt`` (selecting from ``jobs``) narrowed to the jobs within ``flt``."""
    if flt.states:
        stmt = stmt.where(Job.state.in_(flt.states))
    if flt.order_id:
        stmt = stmt.where(Job.order_id == flt.order_id)
    if flt.case_id:
        stmt = stmt.where(Job.case_id == flt.case_id)
    if flt.controller:
        stmt = stmt.where(Job.controller == flt.controller)
    if flt.created_from:
        stmt = stmt.where(Job.created_at >= flt.created_from)
    if flt.created_to:
        stmt = stmt.where(Job.created_at < flt.created_to)
    if flt.submitted_by is not None:
        stmt = stmt.where(Job.submitted_by == flt.submitted_by)
    if flt.error_kind:
        stmt = stmt.where(Job.error_kind == flt.error_kind)
    if flt.text:
        stmt = stmt.where(
            or_(
                *(
                    column.icontains(flt.text, autoescape=True)
                    for column in (Job.id, Job.order_id, Job.case_id, Job.controller, Job.error)
                )
            )
        )
    return stmt


def count(session: Session, flt: JobFilter, *, state: str | None = None) -> int:
    stmt = where(select(func.count()).select_from(Job), flt)
    if state is not None:
        stmt = stmt.where(Job.state == state)
    return int(session.scalar(stmt) or 0)


def count_by_state(session: Session) -> dict[str, int]:
    return dict(session.execute(select(Job.state, func.count()).group_by(Job.state)).all())


# --- one keyset pagination -------------------------------------------------------------------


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


def older_than(cursor: str) -> ColumnElement[bool]:
    """The jobs after ``cursor`` in newest-first order."""
    when, job_id = decode_cursor(cursor)
    return or_(Job.created_at < when, and_(Job.created_at == when, Job.id < job_id))


def newer_than(cursor: str) -> ColumnElement[bool]:
    """The jobs before ``cursor`` in newest-first order (submitted after it)."""
    when, job_id = decode_cursor(cursor)
    return or_(Job.created_at > when, and_(Job.created_at == when, Job.id > job_id))


def newest_first(stmt: Select[*_Columns], limit: int) -> Select[*_Columns]:
    return stmt.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit)


def keyset_page(
    session: Session,
    stmt: Select[Any],
    make: Callable[[Row[Any]], T],
    *,
    limit: int,
    cursor: str | None,
) -> tuple[list[T], str | None]:
    """One page of ``stmt`` newest first, and the cursor of the next page (None: the last).
    ``make`` turns a result row into an item. Raises ValueError for a foreign cursor."""
    if cursor:
        stmt = stmt.where(older_than(cursor))
    items: list[Any] = [make(r) for r in session.execute(newest_first(stmt, limit + 1))]
    next_cursor = encode_cursor(items[limit - 1]) if len(items) > limit else None
    return items[:limit], next_cursor


def list_page(
    session: Session, flt: JobFilter, *, limit: int, cursor: str | None
) -> tuple[list[Job], str | None]:
    """Jobs within ``flt``, newest first, keyset-paginated."""
    return keyset_page(session, where(select(Job), flt), _job, limit=limit, cursor=cursor)


def _job(row: Row[Any]) -> Job:
    job: Job = row[0]
    return job


# --- stage claims (conditional updates) --------------------------------------------------------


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
    """Jobs whose next message the broker may have lost:

    - ``queued``, or ``ready`` for an upload, long after their last enqueue;
    - in a compute stage or ``uploading`` whose holder's lease expired (its worker died): at
      once, and again long after the last enqueue while nobody holds it.
    """
    unheld = or_(Job.claim_token.is_(None), Job.lease_expires_at < now)
    return list(
        session.scalars(
            select(Job).where(
                or_(
                    and_(Job.state == "queued", Job.enqueued_at < enqueued_before),
                    and_(
                        Job.state == "ready",
                        Job.controller.is_not(None),
                        Job.upload_state.in_(["queued", "retrying"]),
                        Job.enqueued_at < enqueued_before,
                    ),
                    and_(
                        Job.state.in_(["registering", "planning", "uploading"]),
                        or_(
                            # Once per expiry (the re-send moves enqueued_at past it) ...
                            and_(
                                Job.lease_expires_at < now, Job.enqueued_at < Job.lease_expires_at
                            ),
                            # ... then like a queued job.
                            and_(unheld, Job.enqueued_at < enqueued_before),
                        ),
                    ),
                )
            )
        )
    )


def require(session: Session, job_id: str, *, for_update: bool = False) -> Job:
    """The job; raises JobNotFoundError."""
    job = get(session, job_id, for_update=for_update)
    if job is None:
        raise JobNotFoundError(f"no job {job_id}")
    return job


def idle_with_backlog(session: Session, *, now: dt.datetime, waiting_since: dt.datetime) -> bool:
    """Jobs have waited for a compute worker since before ``waiting_since`` and no compute
    stage holds a live lease: the compute workers run nothing though there is work."""
    waiting = session.scalar(
        select(Job.id)
        .where(
            or_(Job.state == "queued", and_(Job.state == "planning", Job.claim_token.is_(None))),
            Job.updated_at < waiting_since,
        )
        .limit(1)
    )
    if waiting is None:
        return False
    running = session.scalar(
        select(Job.id)
        .where(Job.state.in_(["registering", "planning"]), Job.lease_expires_at > now)
        .limit(1)
    )
    return running is None
