"""The robot gateway's side of a job: the upload marks, under a lease like a compute stage.

``ready`` -> ``uploading`` (:func:`mark_upload_started`, only when ``may_reach_robot``) ->
``done``, back to ``ready`` with the re-send scheduled (transient failure), or ``failed``.
``jobs.upload_state`` says where the upload stands (``states.UPLOAD_STATES``).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any

from sqlalchemy.orm import Session

from services.common import webhooks
from services.common.models import Job, Upload, utcnow
from services.common.repositories import events as events_repo
from services.common.repositories import uploads as uploads_repo
from services.jobs import messages
from services.jobs import repository as jobs_repo
from services.jobs.states import InvalidTransitionError, hold, may_reach_robot, transition


def ready_next(
    session: Session, job: Job, actor: str
) -> Callable[[messages.Dispatch], None] | None:
    """From ``ready``: queue the upload (the returned send runs after the commit) or, without
    a controller, ``done``."""
    if job.controller:
        job.upload_state = "queued"
        job.enqueued_at = utcnow()
        return lambda dispatch: messages.send_upload(dispatch, job)
    transition(session, job, "done", "module built; no controller named", actor)
    return None


def mark_upload_started(
    session: Session, job_id: str, *, lease_s: float, actor: str = "robot_gateway"
) -> Job:
    """``ready`` -> ``uploading`` under a lease of ``lease_s`` (the upload task's time limit).
    A job already ``uploading`` is taken over only when its lease expired (the gateway that
    held it died); while the lease lives a second message is refused, so a module is never
    sent twice at once. Raises InvalidTransitionError."""
    job = jobs_repo.require(session, job_id, for_update=True)
    now = utcnow()
    if job.state == "uploading":
        if job.lease_expires_at is not None and job.lease_expires_at > now:
            raise InvalidTransitionError(job.id, "uploading (another gateway holds it)", job.state)
        hold(job, now, lease_s)
        job.upload_attempts += 1
        job.updated_at = now
        events_repo.add(
            session, job.id, "uploading", "uploading",
            f"upload attempt {job.upload_attempts} to {job.controller} (lease expired)", actor,
        )  # fmt: skip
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
    hold(job, now, lease_s)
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
    dispatch: messages.Dispatch | None = None,
    retry_in_s: float = 0.0,
    actor: str = "robot_gateway",
) -> Job:
    """``uploading`` -> ``done`` (ok), back to ``ready`` (transient failure: the upload is
    sent again through ``dispatch`` after ``retry_in_s``) or ``failed`` (``final`` or
    ``max_attempts`` reached)."""
    job = jobs_repo.require(session, job_id, for_update=True)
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
    again = False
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
        job.claim_token = None
        job.lease_expires_at = None
        job.enqueued_at = utcnow() + dt.timedelta(seconds=retry_in_s)
        transition(session, job, "ready", f"upload failed, will retry: {error}", actor)
        again = True
    if job.callback_url:
        webhooks.add_delivery(session, job, "upload.finished", body)
    session.commit()
    if again and dispatch is not None:
        messages.send_upload(dispatch, job, countdown=retry_in_s)
    return job
