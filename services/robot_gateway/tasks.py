"""Celery task ``robot_gateway.upload_job`` (queue ``upload``): thin, id in, idempotent.

The task re-reads the job, refuses anything not eligible (state, registration status,
approval), uploads through :func:`services.robot_gateway.service.send_job`, and when a transient
failure sent the job back to ``ready`` it sends itself again after ``requeue_countdown_s``.
A redelivered message for a job already ``done`` is refused without touching the controller.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from celery import Celery, Task

from services.common.context import ServiceContext
from services.common.jobs import UPLOAD_QUEUE, UPLOAD_TASK
from services.common.settings import BaseServiceSettings
from services.robot_gateway.settings import GatewaySettings, gateway_settings_from

log = logging.getLogger(__name__)


@dataclass
class GatewayContext(ServiceContext):
    """The gateway worker's context (see ServiceContext)."""

    settings: GatewaySettings


def run_upload(ctx: GatewayContext, app: Celery, job_id: str) -> str:
    from services.robot_gateway.service import send_job

    result, outcome = send_job(ctx.sessions, ctx.store, ctx.settings, job_id)
    log.info(
        "upload of job %s: %s%s",
        job_id,
        result,
        f" ({outcome.error_kind}: {outcome.error})" if outcome and outcome.error else "",
    )
    if result == "retry":
        # Job is `ready` again; the database says so, the message is only the reminder.
        try:
            app.send_task(
                UPLOAD_TASK,
                args=[job_id],
                queue=UPLOAD_QUEUE,
                countdown=ctx.settings.requeue_countdown_s,
            )
        except Exception:
            log.exception("could not re-enqueue the upload of job %s", job_id)
    return result


def register_tasks(app: Celery, settings: BaseServiceSettings) -> None:
    """Register ``robot_gateway.upload_job`` on ``app`` (the gateway's, or the embedded
    worker's)."""
    ctx = GatewayContext(gateway_settings_from(settings))

    @app.task(name=UPLOAD_TASK, bind=True)
    def upload_job(self: Task, job_id: str) -> str:
        return run_upload(ctx, app, job_id)
