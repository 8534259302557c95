"""The operator actions, one table: REST (``POST /api/v1/jobs/{id}/{action}``) and the
dashboard (buttons, labels, bulk retry) both read :data:`ACTIONS` and call :func:`perform`.

An action may run only when ``states.allowed_actions(job)`` lists it; it changes the job in
one transaction (every state change an event with the operator as actor) and sends the job's
next message after the commit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy.orm import Session

from services.common.models import Job, utcnow
from services.common.repositories import artifacts as artifacts_repo
from services.jobs import messages, transfers
from services.jobs import repository as jobs_repo
from services.jobs.states import InvalidTransitionError, allowed_actions, transition

# What an action sends after its commit (None: nothing).
AfterCommit = Callable[[messages.Dispatch], None] | None


@dataclass(frozen=True)
class Action:
    name: str
    label: str  # the dashboard's button
    summary: str  # the REST operation's summary
    target: str  # the state the job moves to
    apply: Callable[[Session, Job, str], AfterCommit]  # (session, job, actor); no commit


def _approve(session: Session, job: Job, actor: str) -> AfterCommit:
    transition(session, job, "ready", "approved by operator", actor)
    job.approved_by = actor
    job.approved_at = utcnow()
    return transfers.ready_next(session, job, actor)


def _retry(session: Session, job: Job, actor: str) -> AfterCommit:
    transition(session, job, "queued", "retry requested", actor)
    _reset_outputs(session, job)
    job.enqueued_at = utcnow()
    return lambda dispatch: messages.send_register(dispatch, job)


def _cancel(session: Session, job: Job, actor: str) -> AfterCommit:
    transition(session, job, "cancelled", "cancelled by operator", actor)
    return None


def _reupload(session: Session, job: Job, actor: str) -> AfterCommit:
    transition(session, job, "ready", "re-upload requested", actor)
    job.upload_attempts = 0
    job.upload_state = "queued"
    job.enqueued_at = utcnow()
    return lambda dispatch: messages.send_upload(dispatch, job)


ACTIONS: dict[str, Action] = {
    a.name: a
    for a in (
        Action("approve", "Approve and send to the robot", "Approve a job that needs review",
               "ready", _approve),
        Action("retry", "Retry", "Run a failed or cancelled job again", "queued", _retry),
        Action("cancel", "Cancel", "Cancel a job", "cancelled", _cancel),
        Action("reupload", "Upload again", "Upload a done job's module to its controller again",
               "ready", _reupload),
    )
}  # fmt: skip


def perform(
    session: Session, name: str, job_id: str, *, actor: str, dispatch: messages.Dispatch
) -> Job:
    """Run action ``name`` on the job. Raises KeyError for an unknown action,
    JobNotFoundError, InvalidTransitionError when the job's state does not allow it."""
    action = ACTIONS[name]
    job = jobs_repo.require(session, job_id, for_update=True)
    if name not in allowed_actions(job):
        raise InvalidTransitionError(job.id, job.state, action.target)
    after = action.apply(session, job, actor)
    session.commit()
    if after is not None:
        after(dispatch)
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
