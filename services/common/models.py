"""All tables of the database of record (SQLAlchemy 2 typed models).

The database is the history: every job, state change, result, artifact, upload and webhook
delivery is here; the broker only carries ids. Schema changes go through Alembic
(``migrations/``); a test checks that autogenerate finds no difference from these models.
"""

from __future__ import annotations

import datetime as dt
import secrets
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def new_message_id() -> str:
    return "msg_" + secrets.token_hex(16)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores no offset)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use UTC-aware datetimes")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UTCDateTime(),
        dict[str, Any]: JSON,
        list[Any]: JSON,
    }


class Job(Base):
    __tablename__ = "jobs"

    # A valid RAPID identifier ("J" + 20 hex digits) so module names can be built from it.
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    order_id: Mapped[str] = mapped_column(String(64), index=True)
    case_id: Mapped[str] = mapped_column(String(64), index=True)
    arch: Mapped[str] = mapped_column(String(8))
    stage: Mapped[int] = mapped_column(Integer)  # aligner stage number in the treatment
    cell: Mapped[str | None] = mapped_column(ForeignKey("cells.name"), nullable=True)
    controller: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True)
    priority: Mapped[int] = mapped_column(Integer, default=5)
    callback_url: Mapped[str | None] = mapped_column(String(2048), nullable=True)
    submitted_by: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(128), nullable=True)
    request_sha256: Mapped[str] = mapped_column(String(64))

    state: Mapped[str] = mapped_column(String(16), index=True)
    progress_stage: Mapped[str | None] = mapped_column(String(32), nullable=True)
    progress_pct: Mapped[float] = mapped_column(Float, default=0.0)
    registration_status: Mapped[str | None] = mapped_column(String(16), nullable=True, index=True)
    # The path stage's own verdict (ok | needs_review): a cut that deviates from the design or
    # runs only inside the robot's margins waits for an operator like a doubtful registration.
    path_status: Mapped[str | None] = mapped_column(String(16), nullable=True, index=True)
    upload_state: Mapped[str | None] = mapped_column(String(16), nullable=True)
    error_kind: Mapped[str | None] = mapped_column(String(32), nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)

    # Deliveries of the current stage (attempt cap against a case that crashes workers).
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    upload_attempts: Mapped[int] = mapped_column(Integer, default=0)
    claim_token: Mapped[str | None] = mapped_column(String(32), nullable=True)
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    enqueued_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)

    model_filename: Mapped[str] = mapped_column(String(255))
    curve_filename: Mapped[str] = mapped_column(String(255))
    model_sha256: Mapped[str] = mapped_column(String(64))
    curve_sha256: Mapped[str] = mapped_column(String(64))
    timings_s: Mapped[dict[str, Any]] = mapped_column(default=dict)

    approved_by: Mapped[str | None] = mapped_column(String(128), nullable=True)
    approved_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)

    events: Mapped[list[JobEvent]] = relationship(
        back_populates="job", order_by="JobEvent.id", cascade="all, delete-orphan"
    )
    artifacts: Mapped[list[Artifact]] = relationship(
        back_populates="job", order_by="Artifact.id", cascade="all, delete-orphan"
    )
    registration: Mapped[RegistrationRecord | None] = relationship(
        back_populates="job", cascade="all, delete-orphan"
    )
    toolpath: Mapped[ToolpathRecord | None] = relationship(
        back_populates="job", cascade="all, delete-orphan"
    )

    __table_args__ = (
        # A retried submission of the same order stage and arch returns the same job.
        UniqueConstraint("order_id", "stage", "arch"),
        UniqueConstraint("submitted_by", "idempotency_key"),
        Index("ix_jobs_created_at_id", "created_at", "id"),
        Index("ix_jobs_state_created_at", "state", "created_at"),
    )


class JobEvent(Base):
    __tablename__ = "job_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    from_state: Mapped[str | None] = mapped_column(String(16), nullable=True)
    to_state: Mapped[str] = mapped_column(String(16))
    reason: Mapped[str] = mapped_column(Text)
    actor: Mapped[str] = mapped_column(String(128))

    job: Mapped[Job] = relationship(back_populates="events")


class Artifact(Base):
    __tablename__ = "artifacts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16))  # input | registration | toolpath
    media_type: Mapped[str] = mapped_column(String(128))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size: Mapped[int] = mapped_column(Integer)
    storage_key: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    job: Mapped[Job] = relationship(back_populates="artifacts")

    __table_args__ = (UniqueConstraint("job_id", "name"),)


class RegistrationRecord(Base):
    """One registration result per job (unique): the exactly-once check of the workers."""

    __tablename__ = "registration_results"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), unique=True, index=True
    )
    status: Mapped[str] = mapped_column(String(16), index=True)
    mean_mm: Mapped[float | None] = mapped_column(Float, nullable=True, index=True)
    max_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    p95_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    inlier_fraction: Mapped[float | None] = mapped_column(Float, nullable=True)
    best_dz_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    reasons: Mapped[list[Any]] = mapped_column(default=list)
    trust: Mapped[dict[str, Any]] = mapped_column(default=dict)
    T_model_curve: Mapped[list[Any]] = mapped_column(default=list)  # 4x4 nested list
    chosen_state: Mapped[dict[str, Any]] = mapped_column(default=dict)
    layers: Mapped[list[Any]] = mapped_column(default=list)
    timings_s: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # RegistrationResult.to_dict() less its per-point keys (those are in the job's artifact
    # registration.json, see services.jobs.stages); deferred: a job's reader never needs it.
    result: Mapped[dict[str, Any]] = mapped_column(default=dict, deferred=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    job: Mapped[Job] = relationship(back_populates="registration")


class ToolpathRecord(Base):
    __tablename__ = "toolpath_summaries"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), unique=True, index=True
    )
    cycle_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    n_points: Mapped[int | None] = mapped_column(Integer, nullable=True)
    modules: Mapped[list[Any]] = mapped_column(default=list)  # module names
    summary: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    job: Mapped[Job] = relationship(back_populates="toolpath")


class ApiKey(Base):
    __tablename__ = "api_keys"

    # Public part of the key ("alk_<id>_<secret>"), used to find the row without a scan.
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    role: Mapped[str] = mapped_column(String(16))
    salt: Mapped[str] = mapped_column(String(64))
    secret_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    # The webhooks of this key's jobs are signed with its secret (sealed: services.common.
    # secretbox); None: with the global ALIGNER_WEBHOOK_SECRET. While a rotation runs (started
    # at ...) they are signed with the previous secret too (None there: the global one).
    webhook_secret_sealed: Mapped[str | None] = mapped_column(Text, nullable=True)
    webhook_previous_secret_sealed: Mapped[str | None] = mapped_column(Text, nullable=True)
    webhook_rotation_started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class DashboardSession(Base):
    """A signed-in dashboard session: the cookie names it, so signing out (or its expiry)
    ends it on the server, and a copied cookie stops working with it."""

    __tablename__ = "dashboard_sessions"

    # 32 random bytes, URL-safe: the cookie carries it signed.
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    key_id: Mapped[str] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column(index=True)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class WebhookDelivery(Base):
    """Outbox and history of webhook POSTs: written with the state change, sent after commit."""

    __tablename__ = "webhook_deliveries"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    # The Standard Webhooks ``webhook-id``: the same on every retry, so a receiver drops a
    # repeat; random, so it never repeats across databases.
    message_id: Mapped[str] = mapped_column(String(64), unique=True, default=new_message_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    event: Mapped[str] = mapped_column(String(32))
    url: Mapped[str] = mapped_column(String(2048))
    body: Mapped[str] = mapped_column(Text)
    state: Mapped[str] = mapped_column(String(16), index=True)  # pending|delivered|failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    last_status_code: Mapped[int | None] = mapped_column(Integer, nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    next_attempt_at: Mapped[dt.datetime | None] = mapped_column(nullable=True, index=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    delivered_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class Cell(Base):
    """A trimming cell profile (robot, tool, work object), stored as the file's text."""

    __tablename__ = "cells"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    filename: Mapped[str] = mapped_column(String(255))
    content: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class Controller(Base):
    """An ABB controller the gateway uploads to. Credentials are never stored here:
    ``username_env``/``password_env`` name environment variables, ``secrets_file`` a file.

    The last connection test (run by the gateway, asked for by the API or the dashboard):
    ``check_state`` pending | ok | failed, when it was asked for and done, and what it found
    (``check_result``: controller and RAPID state, remote directory entries, or the error)."""

    __tablename__ = "controllers"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    host: Mapped[str] = mapped_column(String(255))
    port: Mapped[int] = mapped_column(Integer)
    protocol: Mapped[str] = mapped_column(String(8))  # ftp|sftp|rws1|rws2
    remote_dir: Mapped[str] = mapped_column(String(255), default="")
    rapid_task: Mapped[str] = mapped_column(String(32), default="T_ROB1")
    load_after_upload: Mapped[bool] = mapped_column(Boolean, default=True)
    tls_verify: Mapped[str] = mapped_column(String(16), default="verify")  # verify|insecure|pinned
    tls_fingerprint_sha256: Mapped[str | None] = mapped_column(String(128), nullable=True)
    username_env: Mapped[str | None] = mapped_column(String(128), nullable=True)
    password_env: Mapped[str | None] = mapped_column(String(128), nullable=True)
    secrets_file: Mapped[str | None] = mapped_column(String(1024), nullable=True)
    connect_timeout_s: Mapped[float] = mapped_column(Float, default=5.0)
    io_timeout_s: Mapped[float] = mapped_column(Float, default=30.0)
    last_contact_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    check_state: Mapped[str | None] = mapped_column(String(16), nullable=True)
    check_requested_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    checked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    check_result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Upload(Base):
    """One upload attempt of a job's module to a controller (written by the gateway)."""

    __tablename__ = "uploads"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    controller_id: Mapped[int] = mapped_column(
        ForeignKey("controllers.id", ondelete="CASCADE"), index=True
    )
    attempt: Mapped[int] = mapped_column(Integer)
    protocol: Mapped[str] = mapped_column(String(8))
    remote_path: Mapped[str | None] = mapped_column(String(1024), nullable=True)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    bytes: Mapped[int | None] = mapped_column(Integer, nullable=True)
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    result: Mapped[str | None] = mapped_column(String(16), nullable=True)  # ok|failed|retrying|busy
    error_kind: Mapped[str | None] = mapped_column(String(32), nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    controller_answer: Mapped[str | None] = mapped_column(Text, nullable=True)


class WorkerHeartbeat(Base):
    """A worker process that consumes: written every few seconds by the worker while its
    consumer and pool are up (``services.common.heartbeats``); /readyz reads it."""

    __tablename__ = "worker_heartbeats"

    name: Mapped[str] = mapped_column(String(255), primary_key=True)  # celery hostname
    queues: Mapped[str] = mapped_column(String(255))  # comma-separated
    pid: Mapped[int] = mapped_column(Integer)
    seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
