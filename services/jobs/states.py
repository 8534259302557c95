"""Job and upload states, the one transition table, and the rules read from a job's state.

Every state change goes through :func:`transition`, which writes a ``job_events`` row (time,
from, to, reason, actor) and, for the end states the MES hears about, the webhook outbox row.
"""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Mapping
from typing import Literal, get_args

from sqlalchemy.orm import Session

from services.common import webhooks
from services.common.models import Job, utcnow
from services.common.repositories import events as events_repo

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
TERMINAL = frozenset({"done", "failed", "cancelled"})
# The job moves on without anyone: a worker or the gateway has (or will take) the next step.
# Pages keep polling these; the sweep re-sends their message when the broker lost it.
ACTIVE = frozenset({"queued", "registering", "planning", "ready", "uploading"})
# End states reported to the MES by webhook.
WEBHOOK_STATES = frozenset({"done", "needs_review", "failed"})

# The compute stages: stage -> (state it starts from, state while it runs).
STAGES: Mapping[str, tuple[str, str]] = {
    "register": ("queued", "registering"),
    "plan": ("planning", "planning"),
}

# Where a robot upload stands (``jobs.upload_state``), beside the job's own state.
UploadState = Literal["queued", "uploading", "retrying", "done", "failed"]
UPLOAD_STATES: tuple[UploadState, ...] = get_args(UploadState)


class JobServiceError(Exception):
    """Base of the errors the job domain reports to its callers (the API maps them to 4xx)."""


class JobNotFoundError(JobServiceError):
    pass


class InvalidTransitionError(JobServiceError):
    def __init__(self, job_id: str, from_state: str, to_state: str) -> None:
        super().__init__(f"job {job_id} cannot go from {from_state} to {to_state}")
        self.from_state = from_state
        self.to_state = to_state


def may_reach_robot(job: Job) -> bool:
    """The one rule: a module goes to a robot only when both the registration and the path
    were ``ok``, or an operator approved the job after looking at it."""
    if job.approved_at is not None:
        return True
    return job.registration_status == "ok" and job.path_status == "ok"


def allowed_actions(job: Job) -> list[str]:
    """The operator actions (``services.jobs.actions``) the state machine allows now."""
    allowed = TRANSITIONS.get(job.state, frozenset())
    out = []
    if job.state == "needs_review":
        out.append("approve")
    if "queued" in allowed:
        out.append("retry")
    if "cancelled" in allowed:
        out.append("cancel")
    if job.state == "done" and job.controller:
        out.append("reupload")
    return out


def transition(session: Session, job: Job, to_state: str, reason: str, actor: str) -> None:
    """Move ``job`` to ``to_state`` (no commit). Raises InvalidTransitionError."""
    if to_state not in TRANSITIONS.get(job.state, frozenset()):
        raise InvalidTransitionError(job.id, job.state, to_state)
    from_state = job.state
    now = utcnow()
    job.state = to_state
    job.updated_at = now
    if to_state in TERMINAL or to_state == "needs_review":
        job.finished_at = now
        job.claim_token = None
        job.lease_expires_at = None
    if to_state in TERMINAL:
        job.progress_stage = to_state
    events_repo.add(session, job.id, from_state, to_state, reason, actor)
    if to_state in WEBHOOK_STATES and job.callback_url:
        webhooks.add_delivery(session, job, f"job.{to_state}", {"reason": reason})


def hold(job: Job, now: dt.datetime, lease_s: float) -> None:
    """Give the job's current step to the caller: a new claim token and a lease of
    ``lease_s`` seconds from ``now`` (the caller commits)."""
    job.claim_token = secrets.token_hex(16)
    job.lease_expires_at = now + dt.timedelta(seconds=lease_s)
