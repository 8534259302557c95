"""Prometheus metrics of every process (API, compute worker, gateway), safe with many processes.

With ``PROMETHEUS_MULTIPROC_DIR`` set before this module is imported, each process writes its
values to files of its own there, and a scrape (:func:`scrape_registry`) adds up the files of
every process on the host: both API processes, and under ``aligner serve`` (which points it at
``<data_dir>/metrics`` and empties that at start) the workers too. Files of processes that are
gone keep counting (counters and histograms must not go down); their live gauges are dropped
(``mark_process_dead``) at each scrape. Without the variable a scrape sees this process only.

The figures are observed where they happen: a stage's duration when the worker has recorded
it, an upload attempt when the gateway has made it; gauges of the database (jobs per state)
and the broker are read at scrape time by the API (``services.api.routes.metrics``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, multiprocess
from prometheus_client.core import Metric
from prometheus_client.registry import Collector

from services.common.settings import BaseServiceSettings

log = logging.getLogger(__name__)

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
# This process's metrics when they are not shared through files (tests, a lone process).
PROCESS_REGISTRY = CollectorRegistry(auto_describe=False)

# A registration or a path: a few seconds typically, the task time limit (660 s) at most.
STAGE_BUCKETS = (0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 660.0)
# Queue waits: milliseconds when a worker is free, minutes or more behind a backlog.
WAIT_BUCKETS = (0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 15.0, 30.0, 60.0, 300.0, 900.0, 3600.0)
HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)

STAGE_DURATION = Histogram(
    "aligner_stage_duration_seconds",
    "Duration of a job's stage (registration, planning, upload), observed as it ends",
    ["stage"],
    buckets=STAGE_BUCKETS,
    registry=PROCESS_REGISTRY,
)
STEP_DURATION = Histogram(
    "aligner_step_duration_seconds",
    "Duration of a step inside a stage (planning: path, robot, post ...), as it ends",
    ["stage", "step"],
    buckets=STAGE_BUCKETS,
    registry=PROCESS_REGISTRY,
)
QUEUE_WAIT = Histogram(
    "aligner_queue_wait_seconds",
    "Time a job's message waited in its queue before a worker took it",
    ["queue"],
    buckets=WAIT_BUCKETS,
    registry=PROCESS_REGISTRY,
)
STAGE_RESULTS = Counter(
    "aligner_stage_results",
    "Stages that ended, by result (ok, needs_review, failed) and failure kind",
    ["stage", "result", "error_kind"],
    registry=PROCESS_REGISTRY,
)
UPLOAD_ATTEMPTS = Counter(
    "aligner_upload_attempts",
    "Upload attempts to a controller (each retry counts)",
    ["controller", "protocol"],
    registry=PROCESS_REGISTRY,
)
UPLOAD_FAILURES = Counter(
    "aligner_upload_failures",
    "Upload attempts that failed, by error kind (retried or not)",
    ["controller", "protocol", "error_kind"],
    registry=PROCESS_REGISTRY,
)
UPLOADS = Counter(
    "aligner_uploads",
    "Deliveries of a job's module: done, retry (back to ready), failed (for good), refused",
    ["controller", "protocol", "outcome"],
    registry=PROCESS_REGISTRY,
)
TASKS_RUNNING = Gauge(
    "aligner_tasks_running",
    "Tasks running now, per task (aligner.register_job, robot_gateway.upload_job ...)",
    ["task"],
    multiprocess_mode="livesum",
    registry=PROCESS_REGISTRY,
)
HTTP_REQUESTS = Counter(
    "aligner_http_requests",
    "HTTP requests served",
    ["method", "route", "status"],
    registry=PROCESS_REGISTRY,
)
HTTP_LATENCY = Histogram(
    "aligner_http_request_duration_seconds",
    "HTTP request latency",
    ["method", "route"],
    buckets=HTTP_BUCKETS,
    registry=PROCESS_REGISTRY,
)


def observe_steps(stage: str, timings_s: Mapping[str, float | None], steps: Iterable[str]) -> None:
    """The ``steps`` of ``timings_s`` (seconds) that were measured, into STEP_DURATION."""
    for step in steps:
        value = timings_s.get(step)
        if isinstance(value, int | float):
            STEP_DURATION.labels(stage, step).observe(float(value))


def multiprocess_dir() -> Path | None:
    value = os.environ.get(MULTIPROC_ENV)
    return Path(value) if value else None


def reset_multiprocess_dir(path: Path) -> None:
    """``path`` (created if needed) without metric files: what a deployment does once at its
    start, before any of its processes writes there (never while they run: their counters
    would go down). Only the metric files go, whatever else someone keeps there."""
    path.mkdir(parents=True, exist_ok=True)
    for file in path.glob("*.db"):
        file.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def mark_dead_processes(path: Path) -> list[int]:
    """``mark_process_dead`` for each process that left live gauges in ``path`` and is gone
    (the directory is per host, so the pids are this host's). The pids marked."""
    dead = set()
    for file in path.glob("gauge_live*_*.db"):
        pid_text = file.stem.rsplit("_", 1)[-1]
        if pid_text.isdigit() and not _alive(int(pid_text)):
            dead.add(int(pid_text))
    for pid in sorted(dead):
        multiprocess.mark_process_dead(pid, str(path))
    return sorted(dead)


class _HostCollector(Collector):
    """Every process's files in the multiprocess directory, the dead ones' live gauges dropped."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._files = multiprocess.MultiProcessCollector(None, str(path))

    def collect(self) -> Iterator[Metric]:
        mark_dead_processes(self._path)
        yield from self._files.collect()


class _ProcessCollector(Collector):
    def collect(self) -> Iterator[Metric]:
        yield from PROCESS_REGISTRY.collect()


def scrape_registry(*collectors: Collector) -> CollectorRegistry:
    """What a scrape shows: the host's processes (or this one alone), plus ``collectors``."""
    registry = CollectorRegistry(auto_describe=False)
    path = multiprocess_dir()
    registry.register(_HostCollector(path) if path is not None else _ProcessCollector())
    for collector in collectors:
        registry.register(collector)
    return registry


def serve_metrics(settings: BaseServiceSettings) -> None:
    """With ``settings.metrics_port``: serve this host's metrics at
    ``http://metrics_host:metrics_port/metrics`` (a thread of this process): the workers and
    the gateway, which have no API of their own. That needs the multiprocess directory (the
    pool processes that do the work write there): without it the process exits, as for any
    setting it cannot use."""
    if settings.metrics_port is None:
        return
    from prometheus_client import start_http_server

    if multiprocess_dir() is None:
        log.critical(
            "ALIGNER_METRICS_PORT needs %s: the pool processes share their metrics there",
            MULTIPROC_ENV,
        )
        raise SystemExit(2)
    start_http_server(settings.metrics_port, addr=settings.metrics_host, registry=scrape_registry())
    log.info("metrics at http://%s:%d/metrics", settings.metrics_host, settings.metrics_port)
