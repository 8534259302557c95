"""The API app with the dashboard router, built from the environment (``ALIGNER_*``), for
``uvicorn --factory tests.browser.app:make_app`` in the browser tests."""

from __future__ import annotations

from fastapi import FastAPI

from services.api.app import create_app
from services.api.settings import ApiSettings
from tests.services.api.dashboard.conftest import router_modules


def make_app() -> FastAPI:
    return create_app(ApiSettings(), router_modules=router_modules())
