"""Entry point of the robot gateway worker: ``celery -A services.robot_gateway.main worker
-Q upload`` (``aligner gateway`` runs exactly that). Settings are built once here; logging and
the metrics port as for the compute worker (services.worker.main)."""

from __future__ import annotations

from typing import Any

from celery import Celery
from celery.signals import setup_logging, worker_init

from services.common.celery_app import create_celery
from services.common.logs import configure_logging
from services.common.metrics import serve_metrics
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


_settings: GatewaySettings | None = None
_app: Celery | None = None


def _settings_once() -> GatewaySettings:
    global _settings
    if _settings is None:
        _settings = GatewaySettings()
    return _settings


def __getattr__(name: str) -> object:
    # ``celery -A services.robot_gateway.main`` looks up ``app``; it is built on that first
    # look-up (settings from the environment, once), so importing this module reads nothing.
    global _app
    if name == "app":
        if _app is None:
            _app = create_gateway_app(_settings_once())
        return _app
    raise AttributeError(name)


# Only a worker process sends these (the CLI imports this module for worker_argv alone).
@setup_logging.connect
def _on_setup_logging(**_: Any) -> None:
    configure_logging(_settings_once())


@worker_init.connect
def _on_worker_init(**_: Any) -> None:
    serve_metrics(_settings_once())
