"""Health checks (no auth): /healthz = process up; /readyz = database and broker reachable,
the artifact store usable and a worker consuming each queue (compute, upload), else 503 naming
what is missing."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from sqlalchemy import text

from services.api.deps import ApiContext, get_context
from services.api.problems import ProblemError, problem_responses
from services.api.schemas import Health, Readiness
from services.common import heartbeats
from services.common.celery_app import queue_depths
from services.jobs.messages import QUEUES

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    # On the event loop, not in the thread pool: it answers while every thread serves slow
    # requests (a sync route waits for a free thread).
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, responses=problem_responses(503))
def readyz(ctx: Annotated[ApiContext, Depends(get_context)]) -> Readiness:
    try:
        with ctx.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as exc:
        raise ProblemError(
            503, "database-unavailable", f"database unreachable ({type(exc).__name__})"
        ) from exc
    try:
        queue_depths(ctx.celery)
    except Exception as exc:
        raise ProblemError(
            503, "broker-unavailable", f"broker unreachable ({type(exc).__name__})"
        ) from exc
    try:
        ctx.store.check()
    except Exception as exc:
        raise ProblemError(
            503, "artifact-store-unavailable", f"artifact store unusable ({type(exc).__name__})"
        ) from exc
    with ctx.sessions() as session:
        consumed = heartbeats.consumed_queues(session, max_age_s=ctx.settings.heartbeat_max_age_s)
    missing = [queue for queue in QUEUES if queue not in consumed]
    if missing:
        raise ProblemError(
            503,
            "no-worker",
            f"no worker consumes the {' and '.join(missing)} queue" + "s" * (len(missing) > 1),
        )
    return Readiness(status="ready", database="ok", broker="ok", artifact_store="ok")
