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


def worker_argv(concurrency: int) -> list[str]:
    """The Celery worker command line of the gateway (``aligner gateway`` execs it). Threads:
    uploads wait on the network, and each one holds its controller's lock."""
    import sys

    from services.jobs.messages import UPLOAD_QUEUE

    return [
        sys.executable, "-m", "celery", "-A", __name__, "worker", "-Q", UPLOAD_QUEUE,
        "-c", str(concurrency), "--pool", "threads", "-n", "robot_gateway@%h",
        "--without-gossip", "--without-mingle", "--loglevel", "INFO",
    ]  # fmt: skip


_app: Celery | None = None


def __getattr__(name: str) -> object:
    # ``celery -A services.robot_gateway.main`` looks up ``app``; it is built on that first
    # look-up (settings from the environment, once), so importing this module reads nothing.
    global _app
    if name == "app":
        if _app is None:
            _app = create_gateway_app(GatewaySettings())
        return _app
    raise AttributeError(name)
