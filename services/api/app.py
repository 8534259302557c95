"""``create_app(settings)``: the FastAPI application of the job service.

The routers: health, metrics, jobs, keys, cells, controllers (records, uploads, connection
checks run by the gateway) and the dashboard.
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from celery import Celery
from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import aligner_engine
from services.api import access_log
from services.api.dashboard import routes as dashboard_routes
from services.api.dashboard.login_guard import LoginGuard, LoginLimits
from services.api.deps import ApiContext
from services.api.problems import install_problem_handlers, problem_openapi
from services.api.routes import cells, controllers, health, jobs, keys
from services.api.routes import metrics as metrics_routes
from services.api.settings import ApiSettings
from services.common import logs, metrics
from services.common.celery_app import broker_instance, create_celery, make_dispatch
from services.common.db import make_engine, make_session_factory
from services.common.storage import open_store
from services.jobs.sweep import Sweeper

log = logging.getLogger(__name__)

# Swagger UI from the service's own static files (scripts/vendor_static.sh): a shop-floor
# network has no internet, and a page that loads its scripts from a CDN stays blank there.
SWAGGER_UI = "/static/vendor/swagger-ui"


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
    access_log.install()
    engine = make_engine(settings.db_url, **_pool_options(settings))
    celery_app = celery or create_celery(settings)
    context = ApiContext(
        settings=settings,
        engine=engine,
        sessions=make_session_factory(engine),
        store=open_store(settings),
        celery=celery_app,
        dispatch=make_dispatch(celery_app),
        login_guard=LoginGuard(
            LoginLimits(
                failures_per_address=settings.login_failures_per_address,
                failures_per_key=settings.login_failures_per_key,
                window_s=settings.login_failure_window_s,
                storage_url=settings.login_limit_storage,
            )
        ),
    )

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        _fill_pool(engine, settings)
        sweeper = None
        if settings.run_sweeper:
            sweeper = Sweeper(
                context.sessions,
                settings,
                context.dispatch,
                broker_instance=lambda: broker_instance(celery_app),
            )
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
        docs_url=None,  # served below from the vendored files
        redoc_url=None,  # one contract page is enough; ReDoc would need a CDN or a second copy
        generate_unique_id_function=operation_id,
    )
    app.state.context = context
    app.state.settings = settings
    app.state.metrics = metrics_routes.build_registry(context)
    install_problem_handlers(app)
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(RequestIdMiddleware)  # outermost: the request's every line has its id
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

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API",
            swagger_js_url=f"{SWAGGER_UI}/swagger-ui-bundle.js",
            swagger_css_url=f"{SWAGGER_UI}/swagger-ui.css",
            swagger_favicon_url=f"{SWAGGER_UI}/favicon-32x32.png",
            # No badge from the public validator service: nothing leaves the site.
            swagger_ui_parameters={"validatorUrl": None},
        )

    return app


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operationId: its name (the route function's, e.g. ``submit_job``), so
    generated clients get stable, clean method names."""
    return route.name


class MetricsMiddleware:
    """Counts and times every request by route template (pure ASGI: the request body streams
    through untouched)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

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
            metrics.HTTP_REQUESTS.labels(scope["method"], path, str(status)).inc()
            metrics.HTTP_LATENCY.labels(scope["method"], path).observe(
                time.perf_counter() - started
            )


REQUEST_ID_HEADER = b"x-request-id"
# A caller's id is taken as is when it is short and plain (a proxy's or the MES's trace id);
# anything else could forge log lines or fill them, so a new one is made instead.
_SAFE_REQUEST_ID = re.compile(r"[A-Za-z0-9._:-]{1,128}")


def request_id_of(headers: list[tuple[bytes, bytes]]) -> str:
    """The caller's ``X-Request-ID`` when it is sane, else a new random one."""
    for name, value in headers:
        if name.lower() == REQUEST_ID_HEADER:
            candidate = value.decode("latin-1")
            if _SAFE_REQUEST_ID.fullmatch(candidate):
                return candidate
            break
    return uuid.uuid4().hex


class RequestIdMiddleware:
    """Every log line of a request carries its ``request_id`` (the access line too), and the
    response returns it in ``X-Request-ID``. Pure ASGI: each request runs in an asyncio task of
    its own, so the id bound here stays with that request (threads of sync routes copy it)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope["headers"])
        logs.bind(request_id=request_id)

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [
                    (k, v) for k, v in message.get("headers", []) if k.lower() != REQUEST_ID_HEADER
                ]
                headers.append((REQUEST_ID_HEADER, request_id.encode("latin-1")))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_id)
