"""Entry point of the API process alone (production, docker-compose):
``uvicorn --factory services.api.main:app_from_env``. Settings are built once here."""

from __future__ import annotations

from fastapi import FastAPI

from services.api.app import create_app
from services.api.settings import ApiSettings


def app_from_env() -> FastAPI:
    return create_app(ApiSettings())
