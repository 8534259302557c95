"""Read queries of the dashboard (the database only, never the broker).

The jobs list selects only the columns a row shows (never the registration's stored result,
which holds the whole curve), keyset-paginated on ``(created_at, id)`` like the REST API
(``ix_jobs_created_at_id``; with states, ``ix_jobs_state_created_at``). The first page's live
poll asks for the jobs above its top row on the same keyset, through the same filter.
"""

from __future__ import annotations

import datetime as dt
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias, TypeVarTuple

from sqlalchemy import Select, and_, func, or_, select
from sqlalchemy.orm import Session

from services.common.jobs import ACTIVE_STATES, STATES
from services.common.models import (
    Artifact,
    Controller,
    Job,
    JobEvent,
    RegistrationRecord,
    ToolpathRecord,
    Upload,
)
from services.common.repositories import jobs as jobs_repo

# `Select` is generic over its columns' types. The filters keep them; the wide row selects
# (more columns than `select()`'s overloads spell out) are selects of any columns.
_Columns = TypeVarTuple("_Columns")
_AnySelect: TypeAlias = Select[*tuple[Any, ...]]

PAGE_SIZES = (25, 50, 100, 200)
# States the pages keep polling for: the running ones, and `ready` (a built module waiting for
# the gateway; without a controller a job goes on to `done` in the same transaction).
LIVE_STATES = ACTIVE_STATES | {"ready"}
# Bulk retry acts on at most this many jobs per confirmation (the count is shown first).
BULK_RETRY_LIMIT = 1000
RECENT_FAILURES = 5
# The first page of the list grows by at most this many rows submitted after it was rendered;
# past that it only says how many are new (a reload shows them).
NEW_ROWS_LIMIT = 50
# Median registration time over at most this many of today's registrations.
MEDIAN_SAMPLE = 2000


# Failure kinds the list can filter on (services/worker/tasks.py sets them), with their labels.
ERROR_KINDS = {"robot_reach": "arm cannot run the path", "path_planning": "no safe path"}


class FilterError(ValueError):
    """A filter value the dashboard cannot use (shown to the operator)."""


@dataclass(frozen=True)
class JobListFilter:
    """What the jobs list shows; every field round-trips through the page URL."""

    states: tuple[str, ...] = ()
    order_id: str | None = None
    case_id: str | None = None
    controller: str | None = None
    created_from: dt.datetime | None = None
    created_to: dt.datetime | None = None
    text: str | None = None
    error_kind: str | None = None  # e.g. "robot_reach": jobs the cell's arm cannot run

    def query_items(self) -> list[tuple[str, str]]:
        """The URL query of this filter (datetimes as the form's ``datetime-local`` value)."""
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


def _local(when: dt.datetime) -> str:
    return when.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M")


def parse_time(value: str | None, name: str) -> dt.datetime | None:
    """A ``datetime-local`` (or ISO 8601) value, read as UTC when it has no offset."""
    if value is None or not value.strip():
        return None
    try:
        when = dt.datetime.fromisoformat(value.strip())
    except ValueError:
        raise FilterError(f"{name}: {value!r} is not a date and time (YYYY-MM-DDTHH:MM)") from None
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def make_filter(
    states: Sequence[str],
    order_id: str | None,
    case_id: str | None,
    controller: str | None,
    created_from: str | None,
    created_to: str | None,
    text: str | None,
    error_kind: str | None = None,
) -> JobListFilter:
    """Raises FilterError naming the bad value."""
    unknown = [s for s in states if s not in STATES]
    if unknown:
        raise FilterError(f"unknown state {unknown[0]!r} (one of {', '.join(STATES)})")
    if error_kind and error_kind not in ERROR_KINDS:
        raise FilterError(f"unknown failure kind {error_kind!r} (one of {', '.join(ERROR_KINDS)})")

    def clean(value: str | None) -> str | None:
        return value.strip() or None if value is not None else None

    flt = JobListFilter(
        states=tuple(dict.fromkeys(states)),
        order_id=clean(order_id),
        case_id=clean(case_id),
        controller=clean(controller),
        created_from=parse_time(created_from, "from"),
        created_to=parse_time(created_to, "to"),
        text=clean(text),
        error_kind=clean(error_kind),
    )
    if flt.created_from and flt.created_to and flt.created_from >= flt.created_to:
        raise FilterError("the 'from' time must be before the 'to' time")
    return flt


def _where(stmt: Select[*_Columns], flt: JobListFilter) -> Select[*_Columns]:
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
    if flt.error_kind:
        stmt = stmt.where(Job.error_kind == flt.error_kind)
    if flt.text:
        # Free text: a substring of the ids, the controller or the failure reason.
        stmt = stmt.where(
            or_(
                *(
                    column.icontains(flt.text, autoescape=True)
                    for column in (Job.id, Job.order_id, Job.case_id, Job.controller, Job.error)
                )
            )
        )
    return stmt


@dataclass(frozen=True)
class JobRow:
    id: str
    order_id: str
    case_id: str
    arch: str
    stage: int
    state: str
    progress_stage: str | None
    progress_pct: float
    registration_status: str | None
    mean_mm: float | None
    max_mm: float | None
    cycle_time_s: float | None
    controller: str | None
    upload_state: str | None
    error_kind: str | None
    error: str | None
    created_at: dt.datetime
    updated_at: dt.datetime

    @property
    def active(self) -> bool:
        return self.state in LIVE_STATES


ROW_COLUMNS = (
    Job.id,
    Job.order_id,
    Job.case_id,
    Job.arch,
    Job.stage,
    Job.state,
    Job.progress_stage,
    Job.progress_pct,
    Job.registration_status,
    RegistrationRecord.mean_mm,
    RegistrationRecord.max_mm,
    ToolpathRecord.cycle_time_s,
    Job.controller,
    Job.upload_state,
    Job.error_kind,
    Job.error,
    Job.created_at,
    Job.updated_at,
)


def _rows_select() -> _AnySelect:
    return (
        select(*ROW_COLUMNS)
        .select_from(Job)
        .outerjoin(RegistrationRecord, RegistrationRecord.job_id == Job.id)
        .outerjoin(ToolpathRecord, ToolpathRecord.job_id == Job.id)
    )


@dataclass(frozen=True)
class JobPage:
    rows: list[JobRow]
    next_cursor: str | None
    total: int
    failed: int  # failed jobs within the filter (what "retry all failed" would retry)


def _newest_first(stmt: Select[*_Columns], limit: int) -> Select[*_Columns]:
    return stmt.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit)


def _totals(session: Session, flt: JobListFilter) -> tuple[int, int]:
    """Jobs within the filter, and the failed ones among them."""
    total, failed = session.execute(
        _where(
            select(func.count(), func.count().filter(Job.state == "failed")).select_from(Job), flt
        )
    ).one()
    return int(total), int(failed or 0)


def list_jobs(
    session: Session, flt: JobListFilter, *, limit: int, cursor: str | None = None
) -> JobPage:
    """Newest first. Raises ValueError for a cursor this service did not make."""
    stmt = _where(_rows_select(), flt)
    if cursor:
        when, job_id = jobs_repo.decode_cursor(cursor)
        stmt = stmt.where(or_(Job.created_at < when, and_(Job.created_at == when, Job.id < job_id)))
    rows = [JobRow(*r) for r in session.execute(_newest_first(stmt, limit + 1))]
    next_cursor = jobs_repo.encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    total, failed = _totals(session, flt)
    return JobPage(rows=rows[:limit], next_cursor=next_cursor, total=total, failed=failed)


def count_jobs(session: Session, flt: JobListFilter) -> int:
    return _totals(session, flt)[0]


@dataclass(frozen=True)
class _Position:
    """A place on the list's keyset that is no job's (what an empty page knows)."""

    created_at: dt.datetime
    id: str


def top_position(rows: Sequence[JobRow], rendered_at: dt.datetime) -> str:
    """Where the first page's live poll asks for newer jobs from: its top row, or for an empty
    page the time its query ran (every job created after it is new to that page). In the
    cursor encoding, so the REST API's decoder checks it."""
    top = rows[0] if rows else _Position(rendered_at, "")
    return jobs_repo.encode_cursor(top)


@dataclass(frozen=True)
class NewJobs:
    rows: list[JobRow]  # newest first; none when more are new than the page has room for
    count: int  # jobs within the filter above `since`
    since: str  # the newest position the page knows once it shows `rows`

    @property
    def too_many(self) -> bool:
        return self.count > len(self.rows)


def new_jobs(session: Session, flt: JobListFilter, *, since: str, room: int) -> NewJobs:
    """Jobs within the filter above `since` on the list's keyset, newest first: all of them
    when there are at most `room`, else none, only their count (the page says "reload"
    instead of growing by hundreds of rows). Raises ValueError for a position this service did
    not make."""
    when, job_id = jobs_repo.decode_cursor(since)
    room = max(room, 0)
    newer = or_(Job.created_at > when, and_(Job.created_at == when, Job.id > job_id))
    stmt = _newest_first(_where(_rows_select(), flt).where(newer), room + 1)
    rows = [JobRow(*r) for r in session.execute(stmt)]
    if len(rows) <= room:
        since = jobs_repo.encode_cursor(rows[0]) if rows else since
        return NewJobs(rows=rows, count=len(rows), since=since)
    count = session.scalar(_where(select(func.count()).select_from(Job), flt).where(newer))
    return NewJobs(rows=[], count=int(count or 0), since=since)


def job_rows(session: Session, job_ids: Sequence[str]) -> list[JobRow]:
    """The rows of these jobs (live updates of the list)."""
    if not job_ids:
        return []
    return [JobRow(*r) for r in session.execute(_rows_select().where(Job.id.in_(job_ids)))]


def failed_ids(session: Session, flt: JobListFilter, limit: int = BULK_RETRY_LIMIT) -> list[str]:
    """Failed jobs within the filter, oldest first."""
    stmt = _where(select(Job.id), flt).where(Job.state == "failed")
    return list(session.scalars(stmt.order_by(Job.created_at, Job.id).limit(limit)))


def count_failed(session: Session, flt: JobListFilter) -> int:
    stmt = _where(select(func.count()).select_from(Job), flt).where(Job.state == "failed")
    return int(session.scalar(stmt) or 0)


@dataclass(frozen=True)
class Counters:
    per_state_today: dict[str, int]
    median_registration_s: float | None
    finished_last_hour: int
    failed_uploads_today: int

    def to_json(self) -> dict[str, Any]:
        return {
            "per_state_today": self.per_state_today,
            "median_registration_s": self.median_registration_s,
            "finished_last_hour": self.finished_last_hour,
            "failed_uploads_today": self.failed_uploads_today,
        }


def start_of_day(now: dt.datetime) -> dt.datetime:
    return now.astimezone(dt.UTC).replace(hour=0, minute=0, second=0, microsecond=0)


def counters(session: Session, now: dt.datetime | None = None) -> Counters:
    """The header figures: jobs submitted today by state, median registration time today,
    jobs finished in the last hour, failed upload attempts today (all UTC)."""
    now = now or dt.datetime.now(dt.UTC)
    today = start_of_day(now)
    per_state = dict(
        session.execute(
            select(Job.state, func.count()).where(Job.created_at >= today).group_by(Job.state)
        ).all()
    )
    timings = session.scalars(
        select(Job.timings_s)
        .join(RegistrationRecord, RegistrationRecord.job_id == Job.id)
        .where(RegistrationRecord.created_at >= today)
        .order_by(RegistrationRecord.created_at.desc())
        .limit(MEDIAN_SAMPLE)
    )
    seconds = [
        float(t["registration"])
        for t in timings
        if isinstance(t, dict) and isinstance(t.get("registration"), int | float)
    ]
    finished = session.scalar(
        select(func.count())
        .select_from(Job)
        .where(Job.state == "done", Job.finished_at >= now - dt.timedelta(hours=1))
    )
    failed_uploads = session.scalar(
        select(func.count())
        .select_from(Upload)
        .where(Upload.result == "failed", Upload.started_at >= today)
    )
    return Counters(
        per_state_today={s: int(per_state.get(s, 0)) for s in STATES},
        median_registration_s=statistics.median(seconds) if seconds else None,
        finished_last_hour=int(finished or 0),
        failed_uploads_today=int(failed_uploads or 0),
    )


def controller_names(session: Session) -> list[str]:
    return list(session.scalars(select(Controller.name).order_by(Controller.name)))


# --- job detail --------------------------------------------------------------------------


@dataclass(frozen=True)
class UploadRow:
    controller: str
    attempt: int
    protocol: str
    remote_path: str | None
    bytes: int | None
    started_at: dt.datetime
    duration_s: float | None
    result: str | None
    error_kind: str | None
    error: str | None
    controller_answer: str | None


def _upload_rows(session: Session, stmt: _AnySelect) -> list[UploadRow]:
    return [UploadRow(*r) for r in session.execute(stmt)]


def _uploads_select() -> _AnySelect:
    return select(
        Controller.name,
        Upload.attempt,
        Upload.protocol,
        Upload.remote_path,
        Upload.bytes,
        Upload.started_at,
        Upload.duration_s,
        Upload.result,
        Upload.error_kind,
        Upload.error,
        Upload.controller_answer,
    ).join(Controller, Controller.id == Upload.controller_id)


def job_uploads(session: Session, job_id: str) -> list[UploadRow]:
    return _upload_rows(
        session, _uploads_select().where(Upload.job_id == job_id).order_by(Upload.id)
    )


def job_events(session: Session, job_id: str) -> list[JobEvent]:
    return list(
        session.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id))
    )


def job_artifacts(session: Session, job_id: str) -> list[Artifact]:
    return list(
        session.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.id))
    )


# --- controllers -------------------------------------------------------------------------


@dataclass
class ControllerView:
    name: str
    protocol: str
    host: str
    port: int
    remote_dir: str
    rapid_task: str
    load_after_upload: bool
    last_contact_at: dt.datetime | None
    current: list[UploadRow] = field(default_factory=list)
    recent_failures: list[UploadRow] = field(default_factory=list)
    jobs_waiting: int = 0


def controllers_overview(session: Session) -> list[ControllerView]:
    views = []
    for c in session.scalars(select(Controller).order_by(Controller.name)):
        base = _uploads_select().where(Upload.controller_id == c.id)
        views.append(
            ControllerView(
                name=c.name,
                protocol=c.protocol,
                host=c.host,
                port=c.port,
                remote_dir=c.remote_dir,
                rapid_task=c.rapid_task,
                load_after_upload=c.load_after_upload,
                last_contact_at=c.last_contact_at,
                current=_upload_rows(
                    session, base.where(Upload.finished_at.is_(None)).order_by(Upload.id.desc())
                ),
                recent_failures=_upload_rows(
                    session,
                    base.where(Upload.result == "failed")
                    .order_by(Upload.id.desc())
                    .limit(RECENT_FAILURES),
                ),
                jobs_waiting=int(
                    session.scalar(
                        select(func.count())
                        .select_from(Job)
                        .where(Job.controller == c.name, Job.state == "ready")
                    )
                    or 0
                ),
            )
        )
    return views
