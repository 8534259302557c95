"""Read models of the dashboard (the database only, never the broker).

The jobs list selects only the columns a row shows (never the registration's stored result,
which holds the whole curve), through the job repository's filter and keyset pagination, the
same the REST API uses. The first page's live poll asks for the jobs above its top row on the
same keyset, through the same filter.
"""

from __future__ import annotations

import datetime as dt
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

from sqlalchemy import Row, Select, func, select
from sqlalchemy.orm import Session

from services.common.models import (
    Controller,
    Job,
    RegistrationRecord,
    ToolpathRecord,
    Upload,
)
from services.jobs import repository as jobs_repo
from services.jobs.repository import JobFilter
from services.jobs.states import ACTIVE, STATES

# The wide row selects (more columns than `select()`'s overloads spell out) are selects of
# any columns.
_AnySelect: TypeAlias = Select[*tuple[Any, ...]]

PAGE_SIZES = (25, 50, 100, 200)
# Bulk retry acts on at most this many jobs per confirmation (the count is shown first).
BULK_RETRY_LIMIT = 1000
RECENT_FAILURES = 5
# The first page of the list grows by at most this many rows submitted after it was rendered;
# past that it only says how many are new (a reload shows them).
NEW_ROWS_LIMIT = 50
# Median registration time over at most this many of today's registrations.
MEDIAN_SAMPLE = 2000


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
        return self.state in ACTIVE

    @classmethod
    def of(cls, row: Row[Any]) -> JobRow:
        return cls(*row)  # type: ignore[call-arg]  # the columns of ROW_COLUMNS, in order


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


def _totals(session: Session, flt: JobFilter) -> tuple[int, int]:
    """Jobs within the filter, and the failed ones among them."""
    total, failed = session.execute(
        jobs_repo.where(
            select(func.count(), func.count().filter(Job.state == "failed")).select_from(Job), flt
        )
    ).one()
    return int(total), int(failed or 0)


def list_jobs(
    session: Session, flt: JobFilter, *, limit: int, cursor: str | None = None
) -> JobPage:
    """Newest first. Raises ValueError for a cursor this service did not make."""
    rows, next_cursor = jobs_repo.keyset_page(
        session, jobs_repo.where(_rows_select(), flt), JobRow.of, limit=limit, cursor=cursor
    )
    total, failed = _totals(session, flt)
    return JobPage(rows=rows, next_cursor=next_cursor, total=total, failed=failed)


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


def new_jobs(session: Session, flt: JobFilter, *, since: str, room: int) -> NewJobs:
    """Jobs within the filter above `since` on the list's keyset, newest first: all of them
    when there are at most `room`, else none, only their count (the page says "reload"
    instead of growing by hundreds of rows). Raises ValueError for a position this service did
    not make."""
    newer = jobs_repo.newer_than(since)
    room = max(room, 0)
    stmt = jobs_repo.newest_first(jobs_repo.where(_rows_select(), flt).where(newer), room + 1)
    rows = [JobRow.of(r) for r in session.execute(stmt)]
    if len(rows) <= room:
        since = jobs_repo.encode_cursor(rows[0]) if rows else since
        return NewJobs(rows=rows, count=len(rows), since=since)
    count = session.scalar(jobs_repo.where(select(func.count()).select_from(Job), flt).where(newer))
    return NewJobs(rows=[], count=int(count or 0), since=since)


def job_rows(session: Session, job_ids: Sequence[str]) -> list[JobRow]:
    """The rows of these jobs (live updates of the list)."""
    if not job_ids:
        return []
    return [JobRow.of(r) for r in session.execute(_rows_select().where(Job.id.in_(job_ids)))]


def failed_ids(session: Session, flt: JobFilter, limit: int = BULK_RETRY_LIMIT) -> list[str]:
    """Failed jobs within the filter, oldest first."""
    stmt = jobs_repo.where(select(Job.id), flt).where(Job.state == "failed")
    return list(session.scalars(stmt.order_by(Job.created_at, Job.id).limit(limit)))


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
    check_state: str | None  # the last connection test: pending | ok | failed
    checked_at: dt.datetime | None
    check_summary: str | None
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
                check_state=c.check_state,
                checked_at=c.checked_at,
                check_summary=check_summary(c.check_result)
                if c.check_state in ("ok", "failed")
                else None,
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


def check_summary(found: dict[str, Any] | None) -> str:
    """One line of what the gateway's connection test found."""
    found = found or {}
    if not found.get("ok"):
        return f"not reachable ({found.get('error_kind')}): {found.get('error')}"
    parts = ["connected"]
    for key, label in (
        ("controller_state", "controller"),
        ("execution_state", "RAPID"),
        ("operation_mode", "mode"),
    ):
        if found.get(key):
            parts.append(f"{label} {found[key]}")
    parts.append(f"{len(found.get('entries') or [])} entries in the remote directory")
    return ", ".join(parts)
