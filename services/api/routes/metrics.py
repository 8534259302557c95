"""Prometheus metrics, read from the database of record at scrape time (operator/admin key).

- ``aligner_jobs{state}``: jobs per state.
- ``aligner_stage_duration_seconds{stage}``: histogram of stage durations of the last
  ``RECENT_JOBS`` finished jobs.
- ``aligner_queue_depth{queue}``: messages waiting in the broker per queue (-1: unreachable).
- ``aligner_http_requests_total`` / ``aligner_http_request_duration_seconds``: this process.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import select

from services.api.auth import Principal, require_role
from services.api.problems import problem_responses
from services.common.celery_app import queue_depths
from services.common.models import Job
from services.jobs import repository as jobs_repo
from services.jobs.states import STATES

router = APIRouter(tags=["metrics"])
RECENT_JOBS = 1000
BUCKETS = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0)


class DatabaseCollector(Collector):
    def __init__(self, context: object) -> None:
        self._ctx = context

    def collect(self) -> Iterator[Metric]:
        ctx = self._ctx
        jobs = GaugeMetricFamily("aligner_jobs", "Jobs per state", labels=["state"])
        durations: dict[str, list[float]] = {"registration": [], "planning": []}
        with ctx.sessions() as session:  # type: ignore[attr-defined]
            counts = jobs_repo.count_by_state(session)
            timings = session.scalars(
                select(Job.timings_s)
                .where(Job.finished_at.is_not(None))
                .order_by(Job.finished_at.desc())
                .limit(RECENT_JOBS)
            )
            for row in timings:
                for stage, values in durations.items():
                    value = (row or {}).get(stage)
                    if isinstance(value, int | float):
                        values.append(float(value))
        for state in STATES:
            jobs.add_metric([state], counts.get(state, 0))
        yield jobs
        hist = HistogramMetricFamily(
            "aligner_stage_duration_seconds",
            f"Stage durations of the last {RECENT_JOBS} finished jobs",
            labels=["stage"],
        )
        for stage, values in durations.items():
            cumulative = [(str(b), sum(1 for v in values if v <= b)) for b in BUCKETS]
            cumulative.append(("+Inf", len(values)))
            hist.add_metric([stage], cumulative, sum(values))
        yield hist
        depth = GaugeMetricFamily(
            "aligner_queue_depth", "Messages waiting per broker queue", labels=["queue"]
        )
        try:
            for queue, n in queue_depths(ctx.celery).items():  # type: ignore[attr-defined]
                depth.add_metric([queue], n)
        except Exception:
            for queue in ("compute", "upload"):
                depth.add_metric([queue], -1)
        yield depth


def build_registry(context: object) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(DatabaseCollector(context))
    return registry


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
