"""Entry point of the API process alone (production, docker-compose):
``uvicorn --factory services.api.main:app_from_env``. Settings are built once here, and the
process's logging is set up here (uvicorn's own loggers included: they are configured before
the factory runs, so this replaces their handlers)."""

from __future__ import annotations

import logging

from fastapi import FastAPI

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common.logs import configure_logging
from services.common.metrics import MULTIPROC_ENV, multiprocess_dir


def app_from_env() -> FastAPI:
    settings = ApiSettings()
    configure_logging(settings)
    if multiprocess_dir() is None:
        logging.getLogger(__name__).warning(
            "%s is not set: /metrics shows the process that answers the scrape only", MULTIPROC_ENV
        )
    return create_app(settings)
