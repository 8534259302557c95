"""``create_app(settings)``: the FastAPI application of the job service.

The routers: health, metrics, jobs, keys, cells, controllers (records, uploads, connection
checks run by the gateway) and the dashboard.
"""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from celery import Celery
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from prometheus_client import CollectorRegistry, Counter, Histogram
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import aligner_engine
from services.api.dashboard import routes as dashboard_routes
from services.api.deps import ApiContext
from services.api.problems import install_problem_handlers, problem_openapi
from services.api.routes import cells, controllers, health, jobs, keys
from services.api.routes import metrics as metrics_routes
from services.api.settings import ApiSettings
from services.common.celery_app import create_celery, make_dispatch
from services.common.db import make_engine, make_session_factory
from services.common.storage import open_store
from services.jobs.sweep import Sweeper

log = logging.getLogger(__name__)


def _pool_options(settings: ApiSettings) -> dict[str, int]:
    if settings.db_url.startswith("sqlite"):
        return {}  # SQLite's default pool (one connection per thread) needs no size
    return {"pool_size": settings.db_pool_size, "max_overflow": settings.db_max_overflow}


def _fill_pool(engine: Engine, settings: ApiSettings) -> None:
    """Open the pool's connections before the first request: a burst of submissions right
    after a (re)start would otherwise wait for PostgreSQL to start a backend for each. A
    database that is down is no reason not to start (/readyz says 503 until it is back)."""
    if settings.db_url.startswith("sqlite"):
        return
    opened = []
    try:
        for _ in range(settings.db_pool_size):
            opened.append(engine.connect())
    except OperationalError as exc:
        log.warning("database unavailable at start-up (%s); connecting on demand", exc)
    finally:
        for connection in opened:
            connection.close()


def create_app(
    settings: ApiSettings,
    *,
    celery: Celery | None = None,
) -> FastAPI:
    settings.ensure_dirs()
    engine = make_engine(settings.db_url, **_pool_options(settings))
    celery_app = celery or create_celery(settings)
    context = ApiContext(
        settings=settings,
        engine=engine,
        sessions=make_session_factory(engine),
        store=open_store(settings),
        celery=celery_app,
        dispatch=make_dispatch(celery_app),
    )

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        _fill_pool(engine, settings)
        sweeper = None
        if settings.run_sweeper:
            sweeper = Sweeper(context.sessions, settings, context.dispatch)
            sweeper.start()
        try:
            yield
        finally:
            if sweeper is not None:
                sweeper.stop()
            engine.dispose()

    app = FastAPI(
        title="Aligner CAM job service",
        version=aligner_engine.__version__,
        description=(
            "Submit clear-aligner trimming jobs (dental model + trim line), follow them, fetch "
            "the ABB RAPID module. Every error is RFC 9457 `application/problem+json`. "
            "Authenticate with `Authorization: Bearer <key>` or `X-API-Key: <key>`."
        ),
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
    )
    app.state.context = context
    app.state.settings = settings
    app.state.metrics = metrics_routes.build_registry(context)
    install_problem_handlers(app)
    app.add_middleware(MetricsMiddleware, registry=app.state.metrics)
    for module in (health, metrics_routes, jobs, keys, cells, controllers, dashboard_routes):
        app.include_router(module.router)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            schema.setdefault("components", {}).setdefault("schemas", {}).update(
                jobs.OPENAPI_SCHEMAS
            )
            app.openapi_schema = problem_openapi(schema)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operationId: its name (the route function's, e.g. ``submit_job``), so
    generated clients get stable, clean method names."""
    return route.name


class MetricsMiddleware:
    """Counts and times every request by route template (pure ASGI: the request body streams
    through untouched)."""

    def __init__(self, app: ASGIApp, registry: CollectorRegistry) -> None:
        self.app = app
        self.requests = Counter(
            "aligner_http_requests",
            "HTTP requests served",
            ["method", "route", "status"],
            registry=registry,
        )
        self.latency = Histogram(
            "aligner_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route"],
            registry=registry,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_observed(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_observed)
        finally:
            # The router has put the matched route in the scope by now.
            path = getattr(scope.get("route"), "path", "unmatched")
            self.requests.labels(scope["method"], path, str(status)).inc()
            self.latency.labels(scope["method"], path).observe(time.perf_counter() - started)
