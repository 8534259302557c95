"""A new job from the MES: inputs committed to the store, then the job row, then the message."""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.common.models import Artifact, Controller, Job, utcnow
from services.common.repositories import cells as cells_repo
from services.common.repositories import events as events_repo
from services.common.storage import ArtifactStore, BlobWriter
from services.jobs import messages
from services.jobs import repository as jobs_repo
from services.jobs.states import JobServiceError


class IdempotencyConflictError(JobServiceError):
    """The Idempotency-Key was used before with a different request."""


class UnknownReferenceError(JobServiceError):
    """The submission names a cell or controller that is not registered."""


class OrderClaimedError(JobServiceError):
    """Another submitter's job holds this order_id + stage + arch (one job each: one aligner
    is trimmed once). Names nothing of that job."""

    def __init__(self, sub: Submission) -> None:
        super().__init__(
            f"order {sub.order_id!r} stage {sub.stage} arch {sub.arch!r} was submitted by "
            "another API key; nothing was stored (ask an admin to find out which)"
        )


def new_job_id() -> str:
    # "J" + 20 hex digits: a valid RAPID identifier (letter first, <= 32 chars).
    return "J" + secrets.token_hex(10).upper()


@dataclass(frozen=True)
class InputFile:
    """One submitted file: its name as sent and its bytes, written to the store but not yet
    committed (``blob.sha256`` and ``blob.size`` are known)."""

    filename: str
    media_type: str
    blob: BlobWriter

    @classmethod
    def of_bytes(
        cls, store: ArtifactStore, filename: str, data: bytes, media_type: str = "text/plain"
    ) -> InputFile:
        blob = store.writer()
        blob.write(data)
        return cls(filename, media_type, blob)


@dataclass(frozen=True)
class Submission:
    order_id: str
    case_id: str
    arch: str
    stage: int
    cell: str | None
    controller: str | None
    priority: int
    callback_url: str | None
    model: InputFile
    curve: InputFile

    def request_sha256(self) -> str:
        digest = hashlib.sha256()
        for part in (
            self.order_id,
            self.case_id,
            self.arch,
            str(self.stage),
            self.cell or "",
            self.controller or "",
            str(self.priority),
            self.callback_url or "",
            self.model.blob.sha256,
            self.curve.blob.sha256,
        ):
            digest.update(part.encode() + b"\0")
        return digest.hexdigest()


def submit_job(
    session: Session,
    store: ArtifactStore,
    sub: Submission,
    *,
    submitted_by: str | None,
    actor: str,
    idempotency_key: str | None,
    dispatch: messages.Dispatch,
) -> tuple[Job, bool]:
    """Commit the staged inputs (``sub``'s writers, of ``store``) to the store, then the job,
    then enqueue registration.

    Returns (job, created). A repeated Idempotency-Key, or a repeated order_id+stage+arch of
    the same submitter, returns the existing job (created False). Raises
    IdempotencyConflictError when the key was used with a different request,
    OrderClaimedError when another submitter's job holds the order stage and arch,
    UnknownReferenceError for an unknown cell or controller.
    """
    request_hash = sub.request_sha256()
    if idempotency_key is not None:
        existing = jobs_repo.by_idempotency_key(session, submitted_by, idempotency_key)
        if existing is not None:
            if existing.request_sha256 != request_hash:
                raise IdempotencyConflictError(
                    "this Idempotency-Key was already used with a different request"
                )
            return existing, False
    existing = jobs_repo.by_order_stage(session, sub.order_id, sub.stage, sub.arch)
    if existing is not None:
        return _own(existing, sub, submitted_by), False
    if sub.cell is not None and cells_repo.get(session, sub.cell) is None:
        raise UnknownReferenceError(f"unknown cell {sub.cell!r}")
    if sub.controller is not None and not _controller_exists(session, sub.controller):
        raise UnknownReferenceError(f"unknown controller {sub.controller!r}")

    now = utcnow()
    job = Job(
        id=new_job_id(),
        order_id=sub.order_id,
        case_id=sub.case_id,
        arch=sub.arch,
        stage=sub.stage,
        cell=sub.cell,
        controller=sub.controller,
        priority=sub.priority,
        callback_url=sub.callback_url,
        submitted_by=submitted_by,
        idempotency_key=idempotency_key,
        request_sha256=request_hash,
        state="queued",
        progress_stage="queued",
        progress_pct=0.0,
        model_filename=sub.model.filename,
        curve_filename=sub.curve.filename,
        model_sha256=sub.model.blob.sha256,
        curve_sha256=sub.curve.blob.sha256,
        timings_s={},
        attempts=0,
        upload_attempts=0,
        # Known empty: set so that reading them answers without a query.
        registration=None,
        toolpath=None,
        created_at=now,
        updated_at=now,
        enqueued_at=now,
    )
    session.add(job)
    events_repo.add(session, job.id, None, "queued", "submitted", actor)
    try:
        # The unique constraints are checked here, before an input is made durable: a
        # submission that loses to a concurrent one stores nothing.
        session.flush()
    except IntegrityError:
        session.rollback()
        winner = None
        if idempotency_key is not None:
            winner = jobs_repo.by_idempotency_key(session, submitted_by, idempotency_key)
        if winner is None:
            winner = jobs_repo.by_order_stage(session, sub.order_id, sub.stage, sub.arch)
        if winner is None:
            raise
        return _own(winner, sub, submitted_by), False
    # Durable before the job row commits, so a committed job never lacks its inputs.
    stored = store.commit_together([sub.model.blob, sub.curve.blob])
    for role, received, blob in (("model", sub.model, stored[0]), ("curve", sub.curve, stored[1])):
        session.add(
            Artifact(
                job=job,
                name=input_name(role, received.filename),
                kind="input",
                media_type=received.media_type,
                sha256=blob.sha256,
                size=blob.size,
                storage_key=blob.key,
            )
        )
    session.commit()
    messages.send_register(dispatch, job)
    return job, True


def _own(job: Job, sub: Submission, submitted_by: str | None) -> Job:
    """``job`` when this submitter made it; a replay never hands out another submitter's job."""
    if job.submitted_by != submitted_by:
        raise OrderClaimedError(sub)
    return job


def input_name(role: str, filename: str) -> str:
    suffix = filename.rsplit(".", 1)[-1].lower() if "." in filename else "bin"
    return f"input_{role}.{suffix}"


def _controller_exists(session: Session, name: str) -> bool:
    return session.scalars(select(Controller.id).where(Controller.name == name)).first() is not None
