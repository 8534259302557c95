"""What goes to the broker: task names, queues, and the one way to send a job's next step.

The broker carries ids only; the database is the history. Every message is sent after the
commit that made it due, by a ``Dispatch`` the caller supplies, with the job's priority
(0 the most urgent; see ``services.common.celery_app``). A lost message is re-sent by the
sweep (``services.jobs.sweep``) through the same functions.
"""

from __future__ import annotations

from typing import Protocol

from services.common.models import Job

REGISTER_TASK = "aligner.register_job"
PLAN_TASK = "aligner.plan_job"
UPLOAD_TASK = "robot_gateway.upload_job"
CHECK_CONTROLLER_TASK = "robot_gateway.check_controller"
COMPUTE_QUEUE = "compute"
UPLOAD_QUEUE = "upload"
QUEUES = (COMPUTE_QUEUE, UPLOAD_QUEUE)
# A controller check is an operator waiting at a screen: ahead of every job.
CHECK_PRIORITY = 0


class Dispatch(Protocol):
    """Sends one task message: ``(task name, id, queue, priority)``, optionally delayed."""

    def __call__(
        self, task: str, key: str, queue: str, priority: int, *, countdown: float = 0.0
    ) -> None: ...


def send_register(dispatch: Dispatch, job: Job) -> None:
    dispatch(REGISTER_TASK, job.id, COMPUTE_QUEUE, job.priority)


def send_plan(dispatch: Dispatch, job: Job) -> None:
    dispatch(PLAN_TASK, job.id, COMPUTE_QUEUE, job.priority)


def send_upload(dispatch: Dispatch, job: Job, *, countdown: float = 0.0) -> None:
    dispatch(UPLOAD_TASK, job.id, UPLOAD_QUEUE, job.priority, countdown=countdown)


def send_stage(dispatch: Dispatch, job: Job) -> None:
    """The message of whatever step the job waits for (the sweep's re-send)."""
    if job.state in ("queued", "registering"):
        send_register(dispatch, job)
    elif job.state == "planning":
        send_plan(dispatch, job)
    elif job.state in ("ready", "uploading"):
        send_upload(dispatch, job)


def send_controller_check(dispatch: Dispatch, controller: str) -> None:
    dispatch(CHECK_CONTROLLER_TASK, controller, UPLOAD_QUEUE, CHECK_PRIORITY)
