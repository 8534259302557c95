"""The gateway's Celery tasks (queue ``upload``): thin, id in, idempotent.

``robot_gateway.upload_job``:
the task re-reads the job, refuses anything not eligible (state, registration status,
approval) and uploads through :func:`services.robot_gateway.service.send_job`; a transient
failure sends the job back to ``ready`` and its upload again after ``requeue_countdown_s``
(through ``Dispatch``, with the job's priority). A redelivered message for a job already
``done`` is refused without touching the controller.

``robot_gateway.check_controller``: the connection test an admin asked for through the API or
the dashboard; its result is stored on the controller row (the API never connects).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from celery import Celery, Task

from services.common import logs
from services.common.celery_app import make_dispatch
from services.common.context import ServiceContext
from services.common.settings import BaseServiceSettings
from services.jobs import messages
from services.robot_gateway.settings import GatewaySettings, gateway_settings_from

log = logging.getLogger(__name__)


@dataclass
class GatewayContext(ServiceContext):
    """The gateway worker's context (see ServiceContext)."""

    settings: GatewaySettings


def run_upload(ctx: GatewayContext, app: Celery, job_id: str) -> str:
    from services.robot_gateway.service import send_job

    result, outcome = send_job(
        ctx.sessions, ctx.store, ctx.settings, job_id, dispatch=make_dispatch(app)
    )
    log.info(
        "upload of job %s: %s%s",
        job_id,
        result,
        f" ({outcome.error_kind}: {outcome.error})" if outcome and outcome.error else "",
    )
    return result


def run_check(ctx: GatewayContext, name: str) -> str:
    """Test the controller ``name`` and store the result on its row: "ok", "failed", or
    "unknown" (deleted since it was asked for)."""
    from services.common.controllers import ControllerError, CredentialRules
    from services.robot_gateway.service import check_controller

    with ctx.sessions() as session:
        try:
            check = check_controller(session, name, CredentialRules.of(ctx.settings))
        except ControllerError:
            log.warning("controller %s to test is not registered", name)
            return "unknown"
    log.info("controller %s test: %s", name, "ok" if check.ok else f"{check.error_kind}")
    return "ok" if check.ok else "failed"


def register_tasks(app: Celery, settings: BaseServiceSettings) -> None:
    """Register the gateway's tasks on ``app`` (the gateway's, or the embedded worker's)."""
    ctx = GatewayContext(gateway_settings_from(settings))

    @app.task(name=messages.UPLOAD_TASK, bind=True)
    def upload_job(self: Task, job_id: str) -> str:
        ctx.bind_job(job_id)
        return run_upload(ctx, app, job_id)

    @app.task(name=messages.CHECK_CONTROLLER_TASK)
    def check_controller(name: str) -> str:
        logs.bind(controller=name)
        return run_check(ctx, name)
