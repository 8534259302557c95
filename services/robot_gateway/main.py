"""Entry point of the robot gateway worker: ``celery -A services.robot_gateway.main worker
-Q upload`` (``aligner gateway`` runs exactly that). Settings are built once here."""

from __future__ import annotations

from celery import Celery

from services.common.celery_app import create_celery
from services.robot_gateway.settings import GatewaySettings
from services.robot_gateway.tasks import register_tasks


def create_gateway_app(settings: GatewaySettings) -> Celery:
    app = create_celery(settings)
    register_tasks(app, settings)
    return app


def run_worker(settings: GatewaySettings) -> None:
    """Consume the ``upload`` queue in this process (``concurrency`` threads)."""
    from services.common.jobs import UPLOAD_QUEUE

    settings.ensure_dirs()
    app = create_gateway_app(settings)
    worker = app.Worker(
        queues=[UPLOAD_QUEUE],
        concurrency=settings.concurrency,
        pool="threads",
        hostname="robot_gateway@%h",
        loglevel="INFO",
    )
    worker.start()


settings: GatewaySettings | None = None


def __getattr__(name: str) -> object:
    # ``celery -A services.robot_gateway.main`` looks up ``app``; build it only then, so
    # importing this module for create_gateway_app reads no environment.
    if name == "app":
        global settings
        settings = settings or GatewaySettings()
        return create_gateway_app(settings)
    raise AttributeError(name)
