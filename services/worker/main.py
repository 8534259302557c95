"""Entry point of the compute worker: ``celery -A services.worker.main worker -Q compute``.

The settings are built once here (environment ``ALIGNER_*``) and passed down.
"""

from __future__ import annotations

import os
from typing import Any

from celery import Celery
from celery.signals import worker_process_init

from services.common.celery_app import create_celery
from services.jobs.messages import UPLOAD_QUEUE
from services.worker.settings import WorkerSettings
from services.worker.tasks import WorkerContext, register_tasks


def create_worker_app(settings: WorkerSettings) -> Celery:
    app = create_celery(settings)
    register_tasks(app, WorkerContext(settings=settings, app=app))
    _include_gateway_tasks(app, settings)
    return app


def _include_gateway_tasks(app: Celery, settings: WorkerSettings) -> None:
    """A worker asked to consume the upload queue too runs the gateway's tasks."""
    if UPLOAD_QUEUE not in settings.queues.split(","):
        return
    from services.robot_gateway import tasks as gateway_tasks

    gateway_tasks.register_tasks(app, settings)


def lower_cpu_priority(settings: WorkerSettings) -> None:
    """Make this task process nicer by ``settings.cpu_nice`` (once per process)."""
    if settings.cpu_nice:
        os.nice(settings.cpu_nice)


settings = WorkerSettings()
app = create_worker_app(settings)


@worker_process_init.connect
def _on_process_init(**_: Any) -> None:
    lower_cpu_priority(settings)
