"""Celery tasks of the compute worker: thin — id in, claim, engine call, persist, enqueue next.

Each task re-loads the job and claims its stage first, so a redelivered message (worker killed,
broker restart, sweep) is harmless: a stage that another live worker holds is retried after
that worker's lease; a finished stage is skipped. Results are written in one transaction by
the service layer, which enqueues the next step after the commit.
"""

from __future__ import annotations

import logging
import re
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from celery import Celery, Task
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy.exc import OperationalError

from services.common.celery_app import make_dispatch
from services.common.context import ServiceContext
from services.common.models import Job
from services.common.repositories import cells as cells_repo
from services.jobs import messages, stages
from services.jobs import repository as jobs_repo
from services.worker.settings import WorkerSettings

log = logging.getLogger(__name__)

# Share of the progress bar per stage (registration includes the z-layer search).
REGISTER_SHARE = 70.0
TRANSIENT_RETRY_LIMIT = 5


class StageAbandonedError(Exception):
    """This worker lost the job (cancelled, or its lease was taken over): stop the work."""


@dataclass
class WorkerContext(ServiceContext):
    """What the compute tasks need (see ServiceContext), plus the Celery app to dispatch with."""

    settings: WorkerSettings
    app: Celery

    @cached_property
    def dispatch(self) -> messages.Dispatch:
        return make_dispatch(self.app)


@dataclass
class _Lease:
    """Refreshes the stage lease every lease/3 s while the engine runs."""

    ctx: WorkerContext
    claim: stages.Claim
    lost: threading.Event = field(default_factory=threading.Event)
    _stop: threading.Event = field(default_factory=threading.Event)

    def _run(self) -> None:
        period = self.ctx.settings.job_lease_s / 3
        while not self._stop.wait(period):
            try:
                with self.ctx.sessions() as session:
                    if not stages.extend_lease(session, self.claim, self.ctx.settings.job_lease_s):
                        self.lost.set()
                        return
            except OperationalError:
                log.warning("lease refresh failed for job %s", self.claim.job_id)

    @contextmanager
    def held(self) -> Iterator[_Lease]:
        thread = threading.Thread(target=self._run, name="lease", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            self._stop.set()
            thread.join(timeout=5)


def _progress_writer(
    ctx: WorkerContext, claim: stages.Claim, lease: _Lease, lo: float, hi: float
) -> Callable[[str, float], None]:
    last = [0.0]

    def progress(stage: str, fraction: float) -> None:
        if lease.lost.is_set():
            raise StageAbandonedError(claim.job_id)
        now = time.monotonic()
        if now - last[0] < ctx.settings.progress_interval_s and fraction < 1.0:
            return
        last[0] = now
        pct = lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0)
        with ctx.sessions() as session:
            if not stages.record_progress(session, claim, stage, pct):
                lease.lost.set()
                raise StageAbandonedError(claim.job_id)

    return progress


_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def _input_files(ctx: WorkerContext, job: Job, tmp: Path) -> tuple[Path, Path]:
    """The inputs next to each other under their submitted names (the engine reads files and
    names them in its messages): links to the store's local file (an S3 store downloads it
    once into its cache, so the next stage of the job reads it from there)."""
    paths = []
    for role, filename, digest in (
        ("model", job.model_filename, job.model_sha256),
        ("curve", job.curve_filename, job.curve_sha256),
    ):
        safe = _SAFE_NAME.sub("_", Path(filename).name) or f"{role}.bin"
        target = tmp / role / safe
        target.parent.mkdir()
        target.symlink_to(ctx.store.local_path(digest))
        paths.append(target)
    return paths[0], paths[1]


def _claim(ctx: WorkerContext, task: Task, job_id: str, stage: str) -> stages.Claim | None:
    with ctx.sessions() as session:
        claim = stages.claim_stage(
            session,
            job_id,
            stage,
            lease_s=ctx.settings.job_lease_s,
            max_attempts=ctx.settings.job_max_attempts,
        )
    if isinstance(claim, stages.ClaimRefused):
        if claim.retry_in_s is not None:
            log.info("job %s: %s; retry in %.1fs", job_id, claim.reason, claim.retry_in_s)
            raise task.retry(countdown=claim.retry_in_s, max_retries=None)
        log.info("job %s: %s", job_id, claim.reason)
        return None
    return claim


def _fail(ctx: WorkerContext, claim: stages.Claim, kind: str, message: str) -> None:
    with ctx.sessions() as session:
        stages.fail_stage(session, claim, kind=kind, message=message)


def _transient(ctx: WorkerContext, task: Task, claim: stages.Claim, exc: Exception) -> None:
    """Give the stage back and retry with backoff (database hiccup), then fail for good."""
    retries = task.request.retries or 0
    try:
        with ctx.sessions() as session:
            if retries >= TRANSIENT_RETRY_LIMIT:
                stages.fail_stage(session, claim, kind="transient", message=f"gave up: {exc}")
                return
            stages.release_claim(session, claim)
    except OperationalError:
        log.exception("could not release job %s", claim.job_id)
    raise task.retry(exc=exc, countdown=min(2**retries, 60), max_retries=None)


def run_register(ctx: WorkerContext, task: Task, job_id: str) -> str:
    from aligner_engine import pipeline, registration
    from aligner_engine.config import RegistrationConfig
    from aligner_engine.errors import AlignerError, AlignerInputError
    from aligner_engine.io import read_curve, read_model

    claim = _claim(ctx, task, job_id, "register")
    if claim is None:
        return "skipped"
    lease = _Lease(ctx, claim)
    started = time.monotonic()
    try:
        with lease.held(), tempfile.TemporaryDirectory(prefix="aligner-job-") as tmp:
            with ctx.sessions() as session:
                job = jobs_repo.require(session, job_id)
                model_path, curve_path = _input_files(ctx, job, Path(tmp))
            model = read_model(model_path)
            curve = read_curve(curve_path)
            result = registration.register(
                model,
                curve,
                RegistrationConfig(),
                progress=_progress_writer(ctx, claim, lease, 0.0, REGISTER_SHARE),
            )
            artifacts = pipeline.registration_artifacts(model, result)
        outcome = stages.RegistrationOutcome.from_result(result)
        with ctx.sessions() as session:
            recorded = stages.record_registration(
                session,
                ctx.store,
                claim,
                outcome,
                artifacts,
                elapsed_s=time.monotonic() - started,
                dispatch=ctx.dispatch,
            )
        return "recorded" if recorded is not None else "abandoned"
    except AlignerError as exc:
        _fail(ctx, claim, "input" if isinstance(exc, AlignerInputError) else "engine", str(exc))
        return "failed"
    except StageAbandonedError:
        return "abandoned"
    except SoftTimeLimitExceeded:
        _fail(ctx, claim, "time_limit", "registration exceeded the task time limit")
        return "failed"
    except OperationalError as exc:
        _transient(ctx, task, claim, exc)
        return "retrying"


def run_plan(ctx: WorkerContext, task: Task, job_id: str) -> str:
    import aligner_engine
    from aligner_engine import pipeline, registration
    from aligner_engine.cell import CellProfile, parse_cell_profile
    from aligner_engine.errors import (
        AlignerError,
        AlignerInputError,
        PathPlanningError,
        RobotReachError,
    )
    from aligner_engine.io import read_curve_directions, read_model

    claim = _claim(ctx, task, job_id, "plan")
    if claim is None:
        return "skipped"
    lease = _Lease(ctx, claim)
    started = time.monotonic()
    try:
        with lease.held(), tempfile.TemporaryDirectory(prefix="aligner-job-") as tmp:
            with ctx.sessions() as session:
                job = jobs_repo.require(session, job_id)
                model_path, curve_path = _input_files(ctx, job, Path(tmp))
                assert job.registration is not None, "planning without a registration"
                registered = registration.RegistrationResult.from_dict(job.registration.result)
                cell_row = cells_repo.get(session, job.cell) if job.cell else None
                info = pipeline.ProgramInfo(
                    job_id=job.id,
                    order_id=job.order_id,
                    created_at=job.created_at.isoformat(),
                    input_hashes={"model": job.model_sha256, "curve": job.curve_sha256},
                    engine_version=aligner_engine.__version__,
                )
            cell = (
                parse_cell_profile(cell_row.content, source=f"cell {cell_row.name}")
                if cell_row is not None
                else CellProfile()
            )
            model = read_model(model_path)
            # the design's tool directions (if the curve file has them), row for row with the
            # registered curve, turned into the model frame
            sent = read_curve_directions(curve_path)
            path = pipeline.plan_and_post(
                model,
                registered.registered_curve,
                cell,
                info,
                registration=registered,
                directions=pipeline.directions_on_model(sent.directions, registered),
            )
        with ctx.sessions() as session:
            recorded = stages.record_toolpath(
                session,
                ctx.store,
                claim,
                stages.PathOutcome.from_result(path),
                elapsed_s=time.monotonic() - started,
                dispatch=ctx.dispatch,
            )
        return "recorded" if recorded is not None else "abandoned"
    except AlignerError as exc:
        kind = (
            "robot_reach"  # the cell's arm cannot run the path (the dashboard filters on it)
            if isinstance(exc, RobotReachError)
            else "path_planning"
            if isinstance(exc, PathPlanningError)
            else "input"
            if isinstance(exc, AlignerInputError)
            else "engine"
        )
        _fail(ctx, claim, kind, str(exc))
        return "failed"
    except StageAbandonedError:
        return "abandoned"
    except SoftTimeLimitExceeded:
        _fail(ctx, claim, "time_limit", "path planning exceeded the task time limit")
        return "failed"
    except OperationalError as exc:
        _transient(ctx, task, claim, exc)
        return "retrying"


def register_tasks(app: Celery, ctx: WorkerContext) -> None:
    @app.task(name=messages.REGISTER_TASK, bind=True)
    def register_job(self: Task, job_id: str) -> str:
        return run_register(ctx, self, job_id)

    @app.task(name=messages.PLAN_TASK, bind=True)
    def plan_job(self: Task, job_id: str) -> str:
        return run_plan(ctx, self, job_id)
