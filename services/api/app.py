"""``create_app(settings)``: the FastAPI application of the job service.

Routers are a tuple (:data:`ROUTER_MODULES`), so the robot gateway (controllers, uploads) and
the dashboard add theirs without touching this function; a module not built yet is skipped.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import asynccontextmanager
from typing import Any

from celery import Celery
from fastapi import APIRouter, FastAPI, Request, Response
from fastapi.openapi.utils import get_openapi
from prometheus_client import Counter, Histogram

import aligner_engine
from services.api.deps import ApiContext
from services.api.problems import install_problem_handlers, problem_openapi, problem_response
from services.api.routes import metrics as metrics_routes
from services.api.settings import ApiSettings
from services.common.celery_app import create_celery, make_dispatch
from services.common.db import make_engine, make_session_factory
from services.common.storage import LocalArtifactStore
from services.common.sweeper import Sweeper

ROUTER_MODULES: tuple[str, ...] = (
    "services.api.routes.health",
    "services.api.routes.metrics",
    "services.api.routes.jobs",
    "services.api.routes.keys",
    "services.api.routes.cells",
    "services.api.routes.controllers",  # robot gateway (issue 5)
    "services.api.dashboard.routes",  # dashboard (issue 6)
)
SUBMIT_PATH = "/api/v1/jobs"
# Multipart overhead allowed on top of the two files when checking Content-Length.
MULTIPART_SLACK = 1024 * 1024


def _routers(modules: Sequence[str]) -> list[APIRouter]:
    routers = []
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # Only the router's own module (or its package) missing means "not built yet".
            if exc.name is None or not (name == exc.name or name.startswith(exc.name + ".")):
                raise
            continue
        routers.append(module.router)
    return routers


def create_app(
    settings: ApiSettings,
    *,
    celery: Celery | None = None,
    router_modules: Sequence[str] = ROUTER_MODULES,
) -> FastAPI:
    settings.ensure_dirs()
    engine = make_engine(settings.db_url)
    celery_app = celery or create_celery(settings)
    context = ApiContext(
        settings=settings,
        engine=engine,
        sessions=make_session_factory(engine),
        store=LocalArtifactStore(settings.artifacts_path),
        celery=celery_app,
        dispatch=make_dispatch(celery_app),
    )

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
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
    )
    app.state.context = context
    app.state.settings = settings
    app.state.metrics = metrics_routes.build_registry(context)
    install_problem_handlers(app)
    _install_middleware(app, settings)
    for router in _routers(router_modules):
        app.include_router(router)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = problem_openapi(
                get_openapi(
                    title=app.title,
                    version=app.version,
                    description=app.description,
                    routes=app.routes,
                )
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _install_middleware(app: FastAPI, settings: ApiSettings) -> None:
    requests = Counter(
        "aligner_http_requests",
        "HTTP requests served",
        ["method", "route", "status"],
        registry=app.state.metrics,
    )
    latency = Histogram(
        "aligner_http_request_duration_seconds",
        "HTTP request latency",
        ["method", "route"],
        registry=app.state.metrics,
    )
    max_body = 2 * settings.max_upload_bytes + MULTIPART_SLACK

    @app.middleware("http")
    async def _observe(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        # Refuse an oversize submission before its body is read.
        if request.method == "POST" and request.url.path == SUBMIT_PATH:
            length = request.headers.get("content-length")
            if length is not None and length.isdigit() and int(length) > max_body:
                return problem_response(
                    request,
                    413,
                    "upload-too-large",
                    f"request body is larger than the limit of {max_body} bytes",
                )
        started = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        requests.labels(request.method, path, str(response.status_code)).inc()
        latency.labels(request.method, path).observe(time.perf_counter() - started)
        return response
