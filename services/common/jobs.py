"""The job service layer and the one job state machine.

Routes, workers, the robot gateway and the dashboard change a job only through the functions
here. Each public function commits its own transaction; every state change writes a
``job_events`` row (time, from, to, reason, actor); anything sent to the broker is sent by the
caller-supplied ``dispatch`` after the commit, so a task never sees uncommitted data and a
crash between commit and send is healed by :func:`requeue_stale`.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.common import webhooks
from services.common.models import (
    Artifact,
    Job,
    RegistrationRecord,
    ToolpathRecord,
    Upload,
    utcnow,
)
from services.common.repositories import artifacts as artifacts_repo
from services.common.repositories import events as events_repo
from services.common.repositories import jobs as jobs_repo
from services.common.repositories import uploads as uploads_repo
from services.common.storage import ArtifactStore, BlobWriter

JobState = Literal[
    "queued",
    "registering",
    "planning",
    "needs_review",
    "ready",
    "uploading",
    "done",
    "failed",
    "cancelled",
]
STATES: tuple[JobState, ...] = get_args(JobState)

# The one transition table: state -> states it may move to.
TRANSITIONS: Mapping[str, frozenset[str]] = {
    "queued": frozenset({"registering", "failed", "cancelled"}),
    "registering": frozenset({"planning", "failed", "cancelled"}),
    "planning": frozenset({"ready", "needs_review", "failed", "cancelled"}),
    "needs_review": frozenset({"ready", "cancelled"}),
    "ready": frozenset({"uploading", "done", "cancelled"}),
    "uploading": frozenset({"done", "ready", "failed"}),
    "done": frozenset({"ready"}),  # re-upload to a controller
    "failed": frozenset({"queued"}),  # retry
    "cancelled": frozenset({"queued"}),  # retry
}
TERMINAL_STATES = frozenset({"done", "failed", "cancelled"})
ACTIVE_STATES = frozenset({"queued", "registering", "planning", "uploading"})
# End states reported to the MES by webhook.
WEBHOOK_STATES = frozenset({"done", "needs_review", "failed"})

REGISTER_TASK = "aligner.register_job"
PLAN_TASK = "aligner.plan_job"
UPLOAD_TASK = "robot_gateway.upload_job"
COMPUTE_QUEUE = "compute"
UPLOAD_QUEUE = "upload"

# dispatch(task_name, job_id, queue, priority): sends one task message (after commit);
# priority is the job's, 0 the most urgent (see services.common.celery_app).
Dispatch = Callable[[str, str, str, int], None]


class JobServiceError(Exception):
    """Base of the errors the service layer reports to its callers (API maps them to 4xx)."""


class JobNotFoundError(JobServiceError):
    pass


class InvalidTransitionError(JobServiceError):
    def __init__(self, job_id: str, from_state: str, to_state: str) -> None:
        super().__init__(f"job {job_id} cannot go from {from_state} to {to_state}")
        self.from_state = from_state
        self.to_state = to_state


class IdempotencyConflictError(JobServiceError):
    """The Idempotency-Key was used before with a different request."""


class UnknownReferenceError(JobServiceError):
    """The submission names a cell or controller that is not registered."""


def new_job_id() -> str:
    # "J" + 20 hex digits: a valid RAPID identifier (letter first, <= 32 chars).
    return "J" + secrets.token_hex(10).upper()


def transition(session: Session, job: Job, to_state: str, reason: str, actor: str) -> None:
    """Move ``job`` to ``to_state`` (no commit). Raises InvalidTransitionError."""
    if to_state not in TRANSITIONS.get(job.state, frozenset()):
        raise InvalidTransitionError(job.id, job.state, to_state)
    from_state = job.state
    now = utcnow()
    job.state = to_state
    job.updated_at = now
    if to_state in TERMINAL_STATES or to_state == "needs_review":
        job.finished_at = now
        job.claim_token = None
        job.lease_expires_at = None
    if to_state in TERMINAL_STATES:
        job.progress_stage = to_state
    events_repo.add(session, job.id, from_state, to_state, reason, actor)
    if to_state in WEBHOOK_STATES and job.callback_url:
        webhooks.add_delivery(session, job, f"job.{to_state}", {"reason": reason})


def _require(session: Session, job_id: str, *, for_update: bool = True) -> Job:
    job = jobs_repo.get(session, job_id, for_update=for_update)
    if job is None:
        raise JobNotFoundError(f"no job {job_id}")
    return job


def require_job(session: Session, job_id: str) -> Job:
    """The job (no lock). Raises JobNotFoundError."""
    return _require(session, job_id, for_update=False)


# --- submission -------------------------------------------------------------------------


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
    sub: Submission,
    *,
    submitted_by: str | None,
    actor: str,
    idempotency_key: str | None,
    dispatch: Dispatch,
) -> tuple[Job, bool]:
    """Commit the staged inputs to the store, then the job, then enqueue registration.

    Returns (job, created). A repeated Idempotency-Key, or a repeated order_id+stage+arch,
    returns the existing job (created False). Raises IdempotencyConflictError when the key was
    used with a different request, UnknownReferenceError for an unknown cell or controller.
    """
    from services.common.repositories import cells as cells_repo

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
        return existing, False
    if sub.cell is not None and cells_repo.get(session, sub.cell) is None:
        raise UnknownReferenceError(f"unknown cell {sub.cell!r}")
    if sub.controller is not None and not controller_exists(session, sub.controller):
        raise UnknownReferenceError(f"unknown controller {sub.controller!r}")

    # Durable before the job row commits, so a committed job never lacks its inputs.
    model_blob = sub.model.blob.commit()
    curve_blob = sub.curve.blob.commit()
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
        model_sha256=model_blob.sha256,
        curve_sha256=curve_blob.sha256,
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
    for name, blob, media_type in (
        (input_name("model", sub.model.filename), model_blob, sub.model.media_type),
        (input_name("curve", sub.curve.filename), curve_blob, sub.curve.media_type),
    ):
        session.add(
            Artifact(
                job=job,
                name=name,
                kind="input",
                media_type=media_type,
                sha256=blob.sha256,
                size=blob.size,
                storage_key=blob.key,
            )
        )
    events_repo.add(session, job.id, None, "queued", "submitted", actor)
    try:
        session.commit()
    except IntegrityError:
        # A concurrent identical submission won the unique constraint: return its job.
        session.rollback()
        winner = None
        if idempotency_key is not None:
            winner = jobs_repo.by_idempotency_key(session, submitted_by, idempotency_key)
        if winner is None:
            winner = jobs_repo.by_order_stage(session, sub.order_id, sub.stage, sub.arch)
        if winner is None:
            raise
        return winner, False
    dispatch(REGISTER_TASK, job.id, COMPUTE_QUEUE, job.priority)
    return job, True


def input_name(role: str, filename: str) -> str:
    suffix = filename.rsplit(".", 1)[-1].lower() if "." in filename else "bin"
    return f"input_{role}.{suffix}"


def controller_exists(session: Session, name: str) -> bool:
    from sqlalchemy import select

    from services.common.models import Controller

    return session.scalars(select(Controller.id).where(Controller.name == name)).first() is not None


# --- operator actions --------------------------------------------------------------------


def cancel_job(session: Session, job_id: str, *, actor: str, reason: str = "cancelled") -> Job:
    job = _require(session, job_id)
    transition(session, job, "cancelled", reason, actor)
    session.commit()
    return job


def retry_job(session: Session, job_id: str, *, actor: str, dispatch: Dispatch) -> Job:
    """A failed or cancelled job starts again from registration (its events are kept)."""
    job = _require(session, job_id)
    transition(session, job, "queued", "retry requested", actor)
    _reset_outputs(session, job)
    job.enqueued_at = utcnow()
    session.commit()
    dispatch(REGISTER_TASK, job.id, COMPUTE_QUEUE, job.priority)
    return job


def _reset_outputs(session: Session, job: Job) -> None:
    job.attempts = 0
    job.upload_attempts = 0
    job.error = None
    job.error_kind = None
    job.registration_status = None
    job.path_status = None
    job.upload_state = None
    job.progress_stage = "queued"
    job.progress_pct = 0.0
    job.finished_at = None
    job.started_at = None
    job.claim_token = None
    job.lease_expires_at = None
    job.approved_by = None
    job.approved_at = None
    job.timings_s = {}
    if job.registration is not None:
        session.delete(job.registration)
    if job.toolpath is not None:
        session.delete(job.toolpath)
    artifacts_repo.delete_outputs(session, job.id)
    session.flush()
    session.expire(job, ["artifacts", "registration", "toolpath"])


def approve_job(session: Session, job_id: str, *, actor: str, dispatch: Dispatch) -> Job:
    """An operator releases a `needs_review` job: `ready`, then upload if it names a controller."""
    job = _require(session, job_id)
    transition(session, job, "ready", "approved by operator", actor)
    job.approved_by = actor
    job.approved_at = utcnow()
    send_upload = _finish_ready(session, job, actor)
    session.commit()
    if send_upload:
        dispatch(UPLOAD_TASK, job.id, UPLOAD_QUEUE, job.priority)
    return job


def reupload_job(session: Session, job_id: str, *, actor: str, dispatch: Dispatch) -> Job:
    job = _require(session, job_id)
    if not job.controller:
        raise InvalidTransitionError(job.id, job.state, "uploading")
    transition(session, job, "ready", "re-upload requested", actor)
    job.upload_attempts = 0
    job.upload_state = "queued"
    session.commit()
    dispatch(UPLOAD_TASK, job.id, UPLOAD_QUEUE, job.priority)
    return job


def may_reach_robot(job: Job) -> bool:
    """The one rule: a module goes to a robot only when both the registration and the path
    were ``ok``, or an operator approved the job after looking at it."""
    if job.approved_at is not None:
        return True
    return job.registration_status == "ok" and job.path_status == "ok"


def _finish_ready(session: Session, job: Job, actor: str) -> bool:
    """From `ready`: queue the upload (True: caller sends the task after commit) or `done`."""
    if job.controller:
        job.upload_state = "queued"
        job.enqueued_at = utcnow()
        return True
    transition(session, job, "done", "module built; no controller named", actor)
    return False


# --- worker side -------------------------------------------------------------------------

STAGE_STATES = {"register": ("queued", "registering"), "plan": ("planning", "planning")}


@dataclass(frozen=True)
class Claim:
    job_id: str
    token: str
    attempt: int


@dataclass(frozen=True)
class ClaimRefused:
    """The stage cannot run now: ``retry_in_s`` set means another worker holds a live lease."""

    reason: str
    retry_in_s: float | None = None


def claim_stage(
    session: Session,
    job_id: str,
    stage: str,
    *,
    lease_s: float,
    max_attempts: int,
    actor: str = "worker",
) -> Claim | ClaimRefused:
    """Take ``stage`` of the job for this worker (redelivered tasks are harmless).

    A job whose stage was already delivered ``max_attempts`` times (workers crashed on it)
    ends `failed` instead of looping.
    """
    from_state, to_state = STAGE_STATES[stage]
    now = utcnow()
    token = secrets.token_hex(16)
    lease_until = now + dt.timedelta(seconds=lease_s)
    won = False
    for state in {from_state, to_state}:
        if jobs_repo.try_claim(
            session,
            job_id,
            from_state=state,
            to_state=to_state,
            token=token,
            now=now,
            lease_until=lease_until,
        ):
            won = True
            break
    if not won:
        session.rollback()
        job = jobs_repo.get(session, job_id)
        if job is None:
            return ClaimRefused("no such job")
        if job.state in (from_state, to_state) and job.lease_expires_at is not None:
            wait = (job.lease_expires_at - now).total_seconds()
            return ClaimRefused("another worker holds the stage", retry_in_s=max(wait, 0.5))
        return ClaimRefused(f"job is {job.state}; nothing to do")
    job = _require(session, job_id)
    if job.attempts > max_attempts:
        job.error_kind = "crashed"
        job.error = (
            f"the {stage} stage was started {max_attempts} times without finishing "
            "(worker crash or time limit)"
        )
        transition(session, job, "failed", job.error, actor)
        session.commit()
        return ClaimRefused("attempt cap reached")
    if from_state != to_state and job.state == to_state and not _has_event_to(job, to_state):
        events_repo.add(session, job.id, from_state, to_state, "worker started", actor)
    elif job.attempts > 1:
        events_repo.add(
            session, job.id, to_state, to_state, f"redelivered (attempt {job.attempts})", actor
        )
    if job.started_at is None:
        job.started_at = now
    job.progress_stage = stage
    session.commit()
    return Claim(job_id=job_id, token=token, attempt=job.attempts)


def _has_event_to(job: Job, state: str) -> bool:
    # An event for the current run only: events after the latest `queued`.
    latest = None
    for event in job.events:
        if event.to_state == "queued":
            latest = None
        elif event.to_state == state:
            latest = event
    return latest is not None


def extend_lease(session: Session, claim: Claim, lease_s: float) -> bool:
    ok = jobs_repo.extend_lease(
        session, claim.job_id, claim.token, utcnow() + dt.timedelta(seconds=lease_s)
    )
    session.commit()
    return ok


def record_progress(session: Session, claim: Claim, stage: str, pct: float) -> bool:
    ok = jobs_repo.set_progress(session, claim.job_id, claim.token, stage, round(pct, 1))
    session.commit()
    return ok


def _owned(session: Session, claim: Claim) -> Job | None:
    """The job, locked, if this claim still owns it (not cancelled or taken over)."""
    job = jobs_repo.get(session, claim.job_id, for_update=True)
    if job is None or job.claim_token != claim.token:
        session.rollback()
        return None
    return job


@dataclass(frozen=True)
class ArtifactData:
    name: str
    media_type: str
    data: bytes


def _store_artifacts(
    session: Session, store: ArtifactStore, job: Job, kind: str, items: Iterable[ArtifactData]
) -> None:
    for item in items:
        blob = store.put(item.data)
        existing = artifacts_repo.get(session, job.id, item.name)
        if existing is not None:
            session.delete(existing)
            session.flush()
        session.add(
            Artifact(
                job_id=job.id,
                name=item.name,
                kind=kind,
                media_type=item.media_type,
                sha256=blob.sha256,
                size=blob.size,
                storage_key=blob.key,
            )
        )


@dataclass(frozen=True)
class RegistrationOutcome:
    status: str  # ok | needs_review | failed
    reasons: list[str]
    mean_mm: float | None
    max_mm: float | None
    p95_mm: float | None
    inlier_fraction: float | None
    best_dz_mm: float | None
    trust: dict[str, Any]
    T_model_curve: list[Any]
    chosen_state: dict[str, Any]
    layers: list[Any]
    timings_s: dict[str, Any]
    result: dict[str, Any]


def record_registration(
    session: Session,
    store: ArtifactStore,
    claim: Claim,
    outcome: RegistrationOutcome,
    artifacts: Iterable[ArtifactData],
    *,
    elapsed_s: float,
    dispatch: Dispatch,
    actor: str = "worker",
) -> Job | None:
    """Write the registration (one row per job), its artifacts and the next state in one
    transaction; then enqueue planning. None when this claim no longer owns the job."""
    job = _owned(session, claim)
    if job is None:
        return None
    session.add(
        RegistrationRecord(
            job_id=job.id,
            status=outcome.status,
            mean_mm=outcome.mean_mm,
            max_mm=outcome.max_mm,
            p95_mm=outcome.p95_mm,
            inlier_fraction=outcome.inlier_fraction,
            best_dz_mm=outcome.best_dz_mm,
            reasons=list(outcome.reasons),
            trust=outcome.trust,
            T_model_curve=outcome.T_model_curve,
            chosen_state=outcome.chosen_state,
            layers=outcome.layers,
            timings_s=outcome.timings_s,
            result=outcome.result,
        )
    )
    _store_artifacts(session, store, job, "registration", artifacts)
    job.registration_status = outcome.status
    job.timings_s = {**job.timings_s, "registration": round(elapsed_s, 3)}
    if outcome.status == "failed":
        job.error_kind = "registration"
        job.error = "registration failed: " + "; ".join(outcome.reasons or ["no reason given"])
        transition(session, job, "failed", job.error, actor)
        session.commit()
        return job
    transition(session, job, "planning", f"registration {outcome.status}; planning the path", actor)
    job.attempts = 0
    job.claim_token = None
    job.lease_expires_at = None
    job.progress_stage = "plan"
    job.enqueued_at = utcnow()
    session.commit()
    dispatch(PLAN_TASK, job.id, COMPUTE_QUEUE, job.priority)
    return job


def record_toolpath(
    session: Session,
    store: ArtifactStore,
    claim: Claim,
    summary: dict[str, Any],
    modules: list[str],
    artifacts: Iterable[ArtifactData],
    *,
    elapsed_s: float,
    dispatch: Dispatch,
    actor: str = "worker",
    status: str = "ok",
    reasons: Sequence[str] = (),
) -> Job | None:
    """Store the path stage's outputs; ``status`` (ok | needs_review) and ``reasons`` are the
    path's own verdict, combined with the registration's to decide whether an operator
    must look before the module may reach a robot."""
    job = _owned(session, claim)
    if job is None:
        return None
    job.path_status = status
    cycle = summary.get("cycle_time_s")
    n_points = summary.get("n_targets")
    session.add(
        ToolpathRecord(
            job_id=job.id,
            cycle_time_s=float(cycle) if isinstance(cycle, int | float) else None,
            n_points=int(n_points) if isinstance(n_points, int) else None,
            modules=list(modules),
            summary=summary,
        )
    )
    _store_artifacts(session, store, job, "toolpath", artifacts)
    job.timings_s = {**job.timings_s, "planning": round(elapsed_s, 3)}
    job.progress_pct = 100.0
    send_upload = False
    review = []
    if job.registration_status == "needs_review":
        review.append("registration needs an operator's review")
    if status == "needs_review":
        why = f" ({', '.join(reasons)})" if reasons else ""
        review.append(f"path needs an operator's review{why}")
    if review:
        transition(session, job, "needs_review", "; ".join(review), actor)
    else:
        transition(session, job, "ready", "module built", actor)
        job.claim_token = None
        job.lease_expires_at = None
        send_upload = _finish_ready(session, job, actor)
    session.commit()
    if send_upload:
        dispatch(UPLOAD_TASK, job.id, UPLOAD_QUEUE, job.priority)
    return job


def fail_stage(
    session: Session, claim: Claim, *, kind: str, message: str, actor: str = "worker"
) -> Job | None:
    """End the job `failed` with the message stored (engine input error, path failure...)."""
    job = _owned(session, claim)
    if job is None:
        return None
    job.error_kind = kind
    job.error = message
    transition(session, job, "failed", message, actor)
    session.commit()
    return job


def release_claim(session: Session, claim: Claim) -> None:
    """Give the stage back (transient error; the task retries later)."""
    job = _owned(session, claim)
    if job is None:
        return
    job.claim_token = None
    job.lease_expires_at = None
    session.commit()


# --- gateway side (issue 5 calls these) --------------------------------------------------


def mark_upload_started(session: Session, job_id: str, actor: str = "robot_gateway") -> Job:
    """`ready` -> `uploading`. Only a registration `ok` job, or one an operator approved, may
    reach a robot. Calling it again while uploading (redelivered task) is harmless."""
    job = _require(session, job_id)
    if job.state == "uploading":
        session.commit()
        return job
    if job.state != "ready":
        raise InvalidTransitionError(job.id, job.state, "uploading")
    if not may_reach_robot(job):
        raise InvalidTransitionError(job.id, f"{job.state} (not approved)", "uploading")
    if not job.controller:
        raise InvalidTransitionError(job.id, f"{job.state} (no controller)", "uploading")
    job.upload_attempts += 1
    job.upload_state = "uploading"
    transition(
        session,
        job,
        "uploading",
        f"upload attempt {job.upload_attempts} to {job.controller}",
        actor,
    )
    session.commit()
    return job


def _upload_record(upload: Upload) -> dict[str, Any]:
    return {
        "attempt": upload.attempt,
        "protocol": upload.protocol,
        "remote_path": upload.remote_path,
        "sha256": upload.sha256,
        "bytes": upload.bytes,
        "started_at": upload.started_at.isoformat() if upload.started_at else None,
        "duration_s": upload.duration_s,
        "result": upload.result,
        "error_kind": upload.error_kind,
        "error": upload.error,
    }


def mark_upload_finished(
    session: Session,
    job_id: str,
    ok: bool,
    error: str | None,
    *,
    final: bool = False,
    max_attempts: int = 5,
    actor: str = "robot_gateway",
) -> Job:
    """`uploading` -> `done` (ok), back to `ready` (transient failure, the gateway retries) or
    `failed` (``final`` or ``max_attempts`` reached)."""
    job = _require(session, job_id)
    if job.state != "uploading":
        raise InvalidTransitionError(job.id, job.state, "done" if ok else "ready")
    body: dict[str, Any] = {
        "ok": ok,
        "error": error,
        "attempt": job.upload_attempts,
        "controller": job.controller,
        # Every attempt's record (what the API lists under /jobs/{id}/uploads).
        "uploads": [_upload_record(u) for u in uploads_repo.for_job(session, job.id)],
    }
    if ok:
        job.upload_state = "done"
        transition(session, job, "done", f"module uploaded to {job.controller}", actor)
    elif final or job.upload_attempts >= max_attempts:
        job.upload_state = "failed"
        job.error_kind = "upload"
        job.error = f"upload to {job.controller} failed: {error or 'no reason given'}"
        transition(session, job, "failed", job.error, actor)
    else:
        job.upload_state = "retrying"
        transition(session, job, "ready", f"upload failed, will retry: {error}", actor)
    if job.callback_url:
        webhooks.add_delivery(session, job, "upload.finished", body)
    session.commit()
    return job


# --- sweeps ------------------------------------------------------------------------------


def requeue_stale(session: Session, *, requeue_after_s: float, dispatch: Dispatch) -> list[str]:
    """Enqueue again the jobs whose message the broker may have lost (the database is the
    history; Redis here keeps nothing on disk). Duplicates are harmless: tasks claim first."""
    now = utcnow()
    stale = jobs_repo.stale(
        session, now=now, enqueued_before=now - dt.timedelta(seconds=requeue_after_s)
    )
    sends: list[tuple[str, str, int]] = []
    for job in stale:
        job.enqueued_at = now
        task = REGISTER_TASK if job.state in ("queued", "registering") else PLAN_TASK
        sends.append((task, job.id, job.priority))
    session.commit()
    for task, job_id, priority in sends:
        dispatch(task, job_id, COMPUTE_QUEUE, priority)
    return [job_id for _, job_id, _ in sends]
