"""Celery tasks of the compute worker: thin — id in, claim, engine call, persist, enqueue next.

Each task re-loads the job and claims its stage first, so a redelivered message (worker killed,
broker restart, sweep) is harmless: a stage that another live worker holds is retried after
that worker's lease; a finished stage is skipped. Results are written in one transaction by
the service layer, which enqueues the next step after the commit.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
import re
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from celery import Celery, Task
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy.exc import OperationalError

from aligner_engine.stopwatch import Stopwatch
from services.common import metrics
from services.common.celery_app import make_dispatch
from services.common.context import ServiceContext
from services.common.models import Job, utcnow
from services.common.repositories import cells as cells_repo
from services.common.storage import ArtifactStore, BlobWriter, StoredBlob, parse_key
from services.jobs import messages, stages
from services.jobs import repository as jobs_repo
from services.worker.settings import WorkerSettings

if TYPE_CHECKING:  # the engine is imported in the tasks, after the worker's start-up
    from aligner_engine.registration import RegistrationResult

log = logging.getLogger(__name__)

# Share of the progress bar per stage (registration includes the z-layer search).
REGISTER_SHARE = 70.0
TRANSIENT_RETRY_LIMIT = 5
# Parsed models kept per task process (by content hash): the plan stage of a job that this
# process registered does not read and check the model again.
MODEL_CACHE_SIZE = 2


def preload_engine() -> None:
    """Import the engine (numpy, scipy, libigl, Pillow) and load the picture fonts once, in
    the worker's main process before the pool forks: no task pays for them, and the task
    processes share the pages."""
    from sqlalchemy.orm import configure_mappers

    from aligner_engine import pipeline, plots, registration  # noqa: F401
    from aligner_engine.cell import CellProfile  # noqa: F401
    from aligner_engine.io import read_model  # noqa: F401

    plots.warm_up()
    configure_mappers()  # the ORM's one-off set-up, otherwise done by the first job's query
    # Everything loaded so far lives as long as the process: out of the garbage collector's
    # sight, collections in the task processes do not walk (and so copy) the forked pages.
    gc.freeze()


def warm_up_process(ctx: WorkerContext) -> None:
    """In each task process at start: open its database connection and run the claim path
    once on a job that does not exist (nothing is written), so the first job's claim does
    not pay for the connection and the statements' compilation (~0.2 s measured); with an S3
    store, send its first request."""
    try:
        with ctx.sessions() as session:
            stages.claim_stage(
                session,
                "J-WARM-UP",
                "register",
                lease_s=ctx.settings.job_lease_s,
                max_attempts=ctx.settings.job_max_attempts,
            )
            session.rollback()
    except OperationalError:
        log.warning("database not reachable at worker start; the first job will connect")
    if ctx.store.remote:
        # the same for the S3 client: its connection and its first request's set-up
        try:
            ctx.store.check()
        except Exception:  # only a warm-up: the first job reports a real failure
            log.warning("artifact store not reachable at worker start", exc_info=True)


class _ModelCache:
    """The last few models this process read, keyed by (sha256, file name)."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: OrderedDict[tuple[str, str], Any] = OrderedDict()

    def get(self, key: tuple[str, str]) -> Any | None:
        model = self._items.get(key)
        if model is not None:
            self._items.move_to_end(key)
        return model

    def put(self, key: tuple[str, str], model: Any) -> None:
        self._items[key] = model
        self._items.move_to_end(key)
        while len(self._items) > self._size:
            self._items.popitem(last=False)


_models = _ModelCache(MODEL_CACHE_SIZE)


@dataclass
class _TimedStore:
    """The artifact store, counting the seconds spent writing blobs (the stage's "store")."""

    store: ArtifactStore
    seconds: float = 0.0

    @property
    def remote(self) -> bool:
        return self.store.remote

    def writer(self, max_bytes: int | None = None) -> BlobWriter:
        return self.store.writer(max_bytes)

    def put(self, data: bytes) -> StoredBlob:
        started = time.perf_counter()
        try:
            return self.store.put(data)
        finally:
            self.seconds += time.perf_counter() - started

    def put_many(self, items: Sequence[bytes]) -> list[StoredBlob]:
        started = time.perf_counter()
        try:
            return self.store.put_many(items)
        finally:
            self.seconds += time.perf_counter() - started

    def commit_together(self, blobs: Sequence[BlobWriter]) -> list[StoredBlob]:
        return self.store.commit_together(blobs)

    def get(self, key: str) -> bytes:
        return self.store.get(key)

    def chunks(self, key: str) -> Iterator[bytes]:
        return self.store.chunks(key)

    def exists(self, key: str) -> bool:
        return self.store.exists(key)

    def check(self) -> None:
        self.store.check()

    def local_path(self, key: str) -> Path:
        return self.store.local_path(key)


def _split_store(clock: Stopwatch, store_s: float) -> None:
    """The stage's last step (storing and committing its results) as "store" (writing the
    blobs) and "commit" (the rest: rows, the transaction)."""
    whole = clock.timings.pop("store_commit")
    clock.timings["store"] = store_s
    clock.timings["commit"] = max(whole - store_s, 0.0)


def _queue_wait_s(job: Job) -> float | None:
    if job.enqueued_at is None:
        return None
    return round(max((utcnow() - job.enqueued_at).total_seconds(), 0.0), 4)


def _log_timings(job_id: str, stage: str, timings: Mapping[str, float | None]) -> None:
    # One line per stage, machine-readable (bench/e2e.py reads it); the database holds the
    # same figures except store+commit, which end after the stage's transaction.
    rounded = {k: None if v is None else round(v, 4) for k, v in timings.items()}
    log.info("stage timings %s", json.dumps({"job": job_id, "stage": stage, **rounded}))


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
    # The first write one interval after the start: a registration quicker than that (the
    # usual case) writes none, its record follows at once and says more.
    last = [time.monotonic()]

    def progress(stage: str, fraction: float) -> None:
        if lease.lost.is_set():
            raise StageAbandonedError(claim.job_id)
        now = time.monotonic()
        if now - last[0] < ctx.settings.progress_interval_s:
            return
        last[0] = now
        pct = lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0)
        with ctx.sessions() as session:
            if not stages.record_progress(session, claim, stage, pct):
                lease.lost.set()
                raise StageAbandonedError(claim.job_id)

    return progress


_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def _safe_name(role: str, filename: str) -> str:
    return _SAFE_NAME.sub("_", Path(filename).name) or f"{role}.bin"


INPUT_ROLES = ("model", "curve")


def _input_files(
    ctx: WorkerContext,
    job: Job,
    keys: tuple[str, str],
    tmp: Path,
    roles: Sequence[str] = INPUT_ROLES,
) -> dict[str, Path]:
    """The inputs of ``roles`` (store ``keys``: model, curve) next to each other under their
    submitted names (the engine reads files and names them in its messages), by role. A whole
    blob is linked to the store's local file: an S3 store downloads it into this host's cache,
    where the job's next stage finds it. A slice (both inputs committed as one blob, fetched
    once) is copied out of it into a file of its own."""
    wanted = {role: key for role, key in zip(INPUT_ROLES, keys, strict=True) if role in roles}
    blobs = {parse_key(key).blob for key in wanted.values()}
    if ctx.store.remote and len(blobs) > 1:
        with ThreadPoolExecutor(len(blobs), thread_name_prefix="fetch") as pool:
            list(pool.map(ctx.store.local_path, blobs))
    names = {"model": job.model_filename, "curve": job.curve_filename}
    paths = {}
    for role, key in wanted.items():
        target = tmp / role / _safe_name(role, names[role])
        target.parent.mkdir()
        if parse_key(key).size is None:
            target.symlink_to(ctx.store.local_path(key))
        else:
            with target.open("wb") as out:
                for piece in ctx.store.chunks(key):
                    out.write(piece)
        paths[role] = target
    return paths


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


def _fail(ctx: WorkerContext, claim: stages.Claim, stage: str, kind: str, message: str) -> None:
    with ctx.sessions() as session:
        failed = stages.fail_stage(session, claim, kind=kind, message=message)
    if failed is not None:
        metrics.STAGE_RESULTS.labels(stage, "failed", kind).inc()


def _ended(stage: str, elapsed_s: float, result: str, timings_s: Mapping[str, float]) -> None:
    """The metrics of a stage this worker recorded (``stage``: registration | planning)."""
    metrics.STAGE_DURATION.labels(stage).observe(elapsed_s)
    metrics.observe_steps(stage, timings_s, timings_s.keys())
    error_kind = "registration" if result == "failed" else ""
    metrics.STAGE_RESULTS.labels(stage, result, error_kind).inc()


def _waited(queue_wait_s: float | None) -> None:
    if queue_wait_s is not None:
        metrics.QUEUE_WAIT.labels(messages.COMPUTE_QUEUE).observe(queue_wait_s)


def _transient(
    ctx: WorkerContext, task: Task, claim: stages.Claim, stage: str, exc: Exception
) -> None:
    """Give the stage back and retry with backoff (database hiccup), then fail for good."""
    retries = task.request.retries or 0
    try:
        with ctx.sessions() as session:
            if retries >= TRANSIENT_RETRY_LIMIT:
                if stages.fail_stage(session, claim, kind="transient", message=f"gave up: {exc}"):
                    metrics.STAGE_RESULTS.labels(stage, "failed", "transient").inc()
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
    clock = Stopwatch()
    try:
        with lease.held(), tempfile.TemporaryDirectory(prefix="aligner-job-") as tmp:
            with ctx.sessions() as session:
                job = jobs_repo.require(session, job_id)
                queue_wait = _queue_wait_s(job)
                _waited(queue_wait)
                inputs = stages.input_keys(session, job)
                files = _input_files(ctx, job, inputs, Path(tmp))
                model_key = (job.model_sha256, _safe_name("model", job.model_filename))
            model = read_model(files["model"], ctx.settings.input_limits)
            curve = read_curve(files["curve"], ctx.settings.input_limits)
            _models.put(model_key, model)
            clock.lap("read")
            result = registration.register(
                model,
                curve,
                RegistrationConfig(),
                progress=_progress_writer(ctx, claim, lease, 0.0, REGISTER_SHARE),
            )
            clock.lap("register")
            artifacts = pipeline.registration_artifacts(model, result)
            clock.lap("pictures")
        outcome = stages.RegistrationOutcome.from_result(result)
        engine = {k: v for k, v in result.timings_s.items() if k != "total"}
        # Beside the engine's own steps: the queue wait, reading the inputs, the pictures.
        waited = {} if queue_wait is None else {"queue_wait": queue_wait}
        outcome = dataclasses.replace(
            outcome, timings_s={**outcome.timings_s, **waited, **clock.timings}
        )
        store = _TimedStore(ctx.store)
        elapsed = time.monotonic() - started
        with ctx.sessions() as session:
            # The plan stage is handed to this task, not enqueued: it starts at once, with
            # the model and the result in memory (no broker round trip, no second read).
            recorded = stages.record_registration(
                session,
                store,
                claim,
                outcome,
                artifacts,
                elapsed_s=elapsed,
                dispatch=ctx.dispatch,
                plan_lease_s=ctx.settings.job_lease_s,
            )
        clock.lap("store_commit")
        _split_store(clock, store.seconds)
        _log_timings(job_id, "register", {"queue_wait": queue_wait, **clock.timings, **engine})
        if recorded is None:
            return "abandoned"
        _ended("registration", elapsed, outcome.status, clock.timings)
        plan = stages.plan_claim(recorded)
        if plan is None:
            return "recorded"
    except AlignerError as exc:
        kind = "input" if isinstance(exc, AlignerInputError) else "engine"
        _fail(ctx, claim, "registration", kind, str(exc))
        return "failed"
    except StageAbandonedError:
        return "abandoned"
    except SoftTimeLimitExceeded:
        _fail(ctx, claim, "registration", "time_limit", "registration exceeded the task time limit")
        return "failed"
    except OperationalError as exc:
        _transient(ctx, task, claim, "registration", exc)
        return "retrying"
    return _plan(ctx, task, plan, registered=result, handed=recorded, inputs=inputs)


def run_plan(ctx: WorkerContext, task: Task, job_id: str) -> str:
    claim = _claim(ctx, task, job_id, "plan")
    if claim is None:
        return "skipped"
    return _plan(ctx, task, claim)


def _plan(
    ctx: WorkerContext,
    task: Task,
    claim: stages.Claim,
    *,
    registered: RegistrationResult | None = None,
    handed: Job | None = None,
    inputs: tuple[str, str] | None = None,
) -> str:
    """The plan stage under ``claim``. Straight after this process registered the job
    (``handed``: the job as recorded) it takes that RegistrationResult (``registered``) and
    the store keys of the inputs (``inputs``), and finds the model in this process's cache;
    otherwise it reads what it lacks."""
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

    job_id = claim.job_id
    lease = _Lease(ctx, claim)
    started = time.monotonic()
    clock = Stopwatch()
    try:
        with lease.held(), tempfile.TemporaryDirectory(prefix="aligner-job-") as tmp:
            with ctx.sessions() as session:
                job = jobs_repo.require(session, job_id)
                queue_wait = _queue_wait_s(job)
                _waited(queue_wait)
                model_key = (job.model_sha256, _safe_name("model", job.model_filename))
                model = _models.get(model_key)
                if inputs is None:
                    inputs = stages.input_keys(session, job)
                # the model file only when this process's cache lacks the model
                roles = INPUT_ROLES if model is None else ("curve",)
                files = _input_files(ctx, job, inputs, Path(tmp), roles)
                if registered is None:
                    registered = registration.RegistrationResult.from_dict(
                        stages.registration_result(session, ctx.store, job)
                    )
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
            if model is None:  # registered by another process: read it here
                model = read_model(files["model"], ctx.settings.input_limits)
                _models.put(model_key, model)
            # the design's tool directions (if the curve file has them), row for row with the
            # registered curve, turned into the model frame
            sent = read_curve_directions(files["curve"], ctx.settings.input_limits)
            clock.lap("read")
            path = pipeline.plan_and_post(
                model,
                registered.registered_curve,
                cell,
                info,
                registration=registered,
                directions=pipeline.directions_on_model(sent.directions, registered),
            )
            clock.add(path.timings_s)
        outcome = stages.PathOutcome.from_result(path)
        outcome = dataclasses.replace(
            outcome,
            summary={
                **outcome.summary,
                "timings_s": {"queue_wait": queue_wait, **clock.timings},
            },
        )
        store = _TimedStore(ctx.store)
        elapsed = time.monotonic() - started
        with ctx.sessions() as session:
            recorded = stages.record_toolpath(
                session, store, claim, outcome, elapsed_s=elapsed, dispatch=ctx.dispatch
            )
        clock.lap("store_commit")
        _split_store(clock, store.seconds)
        _log_timings(job_id, "plan", {"queue_wait": queue_wait, **clock.timings})
        if recorded is not None:
            _ended("planning", elapsed, outcome.status, clock.timings)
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
        _fail(ctx, claim, "planning", kind, str(exc))
        return "failed"
    except StageAbandonedError:
        return "abandoned"
    except SoftTimeLimitExceeded:
        _fail(ctx, claim, "planning", "time_limit", "path planning exceeded the task time limit")
        return "failed"
    except OperationalError as exc:
        if handed is None:
            _transient(ctx, task, claim, "planning", exc)
            return "retrying"
        # This task is the registration's: a retry of it would find the job planning and do
        # nothing. The stage goes back and to the queue, where the plan task retries it.
        _hand_back(ctx, claim, handed, exc)
        return "enqueued"


def _hand_back(ctx: WorkerContext, claim: stages.Claim, job: Job, exc: Exception) -> None:
    log.warning("job %s: planning here failed (%s); enqueued instead", claim.job_id, exc)
    try:
        with ctx.sessions() as session:
            stages.release_claim(session, claim)
    except OperationalError:
        log.exception("could not release job %s", claim.job_id)  # the lease runs out
    messages.send_plan(ctx.dispatch, job)


def register_tasks(app: Celery, ctx: WorkerContext) -> None:
    @app.task(name=messages.REGISTER_TASK, bind=True)
    def register_job(self: Task, job_id: str) -> str:
        ctx.bind_job(job_id)
        return run_register(ctx, self, job_id)

    @app.task(name=messages.PLAN_TASK, bind=True)
    def plan_job(self: Task, job_id: str) -> str:
        ctx.bind_job(job_id)
        return run_plan(ctx, self, job_id)
