"""``GET /metrics`` (operator/admin key): Prometheus text.

What the processes observed as it happened (``services.common.metrics``: stage durations,
queue waits, uploads, HTTP requests; added up over every process sharing the multiprocess
directory), plus gauges read at scrape time (:class:`StateCollector`):

- ``aligner_database_up`` / ``aligner_broker_up``: 1 when reachable, else 0;
- ``aligner_jobs{state}``: jobs per state (absent while the database is down);
- ``aligner_queue_depth{queue}``: messages waiting per queue (absent while the broker is down);
- ``aligner_queue_consumers_up{queue}``: 1 when a worker with a fresh heartbeat consumes it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy.exc import SQLAlchemyError

from services.api.auth import Principal, require_role
from services.api.deps import ApiContext
from services.api.problems import problem_responses
from services.common import heartbeats
from services.common.celery_app import queue_depths
from services.common.metrics import scrape_registry
from services.jobs import repository as jobs_repo
from services.jobs.messages import QUEUES
from services.jobs.states import STATES

router = APIRouter(tags=["metrics"])
log = logging.getLogger(__name__)


def _up(name: str, what: str, up: bool) -> GaugeMetricFamily:
    return GaugeMetricFamily(
        name, f"1 when the {what} is reachable from the API, else 0", value=int(up)
    )


class StateCollector(Collector):
    """Gauges of the database and the broker, read when Prometheus scrapes."""

    def __init__(self, context: ApiContext) -> None:
        self._ctx = context

    def collect(self) -> Iterator[Metric]:
        ctx = self._ctx
        try:
            with ctx.sessions() as session:
                counts = jobs_repo.count_by_state(session)
                consumed = heartbeats.consumed_queues(
                    session, max_age_s=ctx.settings.heartbeat_max_age_s
                )
        except SQLAlchemyError as exc:
            log.warning("metrics: database unreachable (%s)", type(exc).__name__)
            yield _up("aligner_database_up", "database", False)
        else:
            yield _up("aligner_database_up", "database", True)
            jobs = GaugeMetricFamily("aligner_jobs", "Jobs per state", labels=["state"])
            for state in STATES:
                jobs.add_metric([state], counts.get(state, 0))
            yield jobs
            consumers = GaugeMetricFamily(
                "aligner_queue_consumers_up",
                "1 when a worker with a fresh heartbeat consumes the queue, else 0",
                labels=["queue"],
            )
            for queue in QUEUES:
                consumers.add_metric([queue], int(queue in consumed))
            yield consumers
        try:
            depths = queue_depths(ctx.celery)
        except Exception as exc:
            log.warning("metrics: broker unreachable (%s)", type(exc).__name__)
            yield _up("aligner_broker_up", "broker", False)
            return
        yield _up("aligner_broker_up", "broker", True)
        depth = GaugeMetricFamily(
            "aligner_queue_depth", "Messages waiting per broker queue", labels=["queue"]
        )
        for queue, n in depths.items():
            depth.add_metric([queue], n)
        yield depth


def build_registry(context: ApiContext) -> CollectorRegistry:
    return scrape_registry(StateCollector(context))


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"description": "Prometheus text format", "content": {"text/plain": {}}},
        **problem_responses(401, 403),
    },
)
def metrics(
    request: Request, _: Annotated[Principal, Depends(require_role("operator", "admin"))]
) -> Response:
    return Response(generate_latest(request.app.state.metrics), media_type=CONTENT_TYPE_LATEST)
