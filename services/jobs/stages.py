"""The compute worker's side of a job: claim a stage under a lease, report progress, record
the engine's results (typed: :meth:`RegistrationOutcome.from_result`,
:meth:`PathOutcome.from_result`; the engine's ``pipeline.Artifact`` is stored as is).

Per-point data never goes into a row: the registration's whole result (with the registered
curve, one entry per curve point) is the artifact ``registration.json``; its row holds the
summary (scores, transform, layers); the path summary's per-point lists stay in ``path.json``.
Reading a job costs the same whatever its inputs held.

A stage is claimed by a conditional UPDATE (state + no live lease), so a redelivered or
re-sent message is harmless; a job whose stage was delivered ``max_attempts`` times without
finishing (its workers died on it) ends ``failed`` with that reason instead of looping.
"""

from __future__ import annotations

import datetime as dt
import json
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session

from services.common.models import (
    Job,
    RegistrationRecord,
    ToolpathRecord,
    utcnow,
)
from services.common.repositories import artifacts as artifacts_repo
from services.common.repositories import events as events_repo
from services.common.storage import ArtifactNotFoundError, ArtifactStore
from services.jobs import messages, transfers
from services.jobs import repository as jobs_repo
from services.jobs.states import STAGES, hold, transition
from services.jobs.submission import input_name

if TYPE_CHECKING:  # the engine is imported by the worker's tasks, not by every importer
    from aligner_engine.pipeline import Artifact as EngineArtifact
    from aligner_engine.pipeline import PathResult
    from aligner_engine.registration import RegistrationResult


@dataclass(frozen=True)
class Claim:
    job_id: str
    token: str
    attempt: int


@dataclass(frozen=True)
class ClaimRefused:
    """The stage cannot run now: ``retry_in_s`` set means another worker holds a live lease."""

    reason: str
    retry_in_s: float | None = None


def claim_stage(
    session: Session,
    job_id: str,
    stage: str,
    *,
    lease_s: float,
    max_attempts: int,
    actor: str = "worker",
) -> Claim | ClaimRefused:
    """Take ``stage`` of the job for this worker (redelivered tasks are harmless)."""
    from_state, to_state = STAGES[stage]
    now = utcnow()
    token = secrets.token_hex(16)
    lease_until = now + dt.timedelta(seconds=lease_s)
    won_from = None
    # The usual case first (a fresh stage), then a redelivery taking over an expired lease.
    for state in dict.fromkeys((from_state, to_state)):
        if jobs_repo.try_claim(
            session,
            job_id,
            from_state=state,
            to_state=to_state,
            token=token,
            now=now,
            lease_until=lease_until,
        ):
            won_from = state
            break
    if won_from is None:
        session.rollback()
        job = jobs_repo.get(session, job_id)
        if job is None:
            return ClaimRefused("no such job")
        if job.state in (from_state, to_state) and job.lease_expires_at is not None:
            wait = (job.lease_expires_at - now).total_seconds()
            return ClaimRefused("another worker holds the stage", retry_in_s=max(wait, 0.5))
        return ClaimRefused(f"job is {job.state}; nothing to do")
    job = jobs_repo.require(session, job_id, for_update=True)
    if job.attempts > max_attempts:
        job.error_kind = "crashed"
        job.error = (
            f"the {stage} stage was started {max_attempts} times without finishing "
            "(worker crash or time limit)"
        )
        transition(session, job, "failed", job.error, actor)
        session.commit()
        return ClaimRefused("attempt cap reached")
    # The job entered to_state with this claim (no event of this run says so yet), or a
    # redelivery finds it there: only then are its events read.
    entered = won_from != to_state or not _has_event_to(job, to_state)
    if from_state != to_state and job.state == to_state and entered:
        events_repo.add(session, job.id, from_state, to_state, "worker started", actor)
    elif job.attempts > 1:
        events_repo.add(
            session, job.id, to_state, to_state, f"redelivered (attempt {job.attempts})", actor
        )
    if job.started_at is None:
        job.started_at = now
    job.progress_stage = stage
    session.commit()
    return Claim(job_id=job_id, token=token, attempt=job.attempts)


def _has_event_to(job: Job, state: str) -> bool:
    # An event for the current run only: events after the latest `queued`.
    latest = None
    for event in job.events:
        if event.to_state == "queued":
            latest = None
        elif event.to_state == state:
            latest = event
    return latest is not None


def extend_lease(session: Session, claim: Claim, lease_s: float) -> bool:
    ok = jobs_repo.extend_lease(
        session, claim.job_id, claim.token, utcnow() + dt.timedelta(seconds=lease_s)
    )
    session.commit()
    return ok


def record_progress(session: Session, claim: Claim, stage: str, pct: float) -> bool:
    ok = jobs_repo.set_progress(session, claim.job_id, claim.token, stage, round(pct, 1))
    session.commit()
    return ok


def _owned(session: Session, claim: Claim) -> Job | None:
    """The job, locked, if this claim still owns it (not cancelled or taken over)."""
    job = jobs_repo.get(session, claim.job_id, for_update=True)
    if job is None or job.claim_token != claim.token:
        session.rollback()
        return None
    return job


def _store_artifacts(
    session: Session,
    store: ArtifactStore,
    job: Job,
    kind: str,
    items: Iterable[EngineArtifact],
) -> None:
    artifacts = list(items)
    # the stage's artifacts as one blob (put_many): one S3 request or one fsync, not one each
    blobs = store.put_many([item.data for item in artifacts])
    artifacts_repo.replace(
        session,
        job.id,
        [
            {
                "name": item.name,
                "kind": kind,
                "media_type": item.media_type,
                "sha256": blob.sha256,
                "size": blob.size,
                "storage_key": blob.key,
            }
            for item, blob in zip(artifacts, blobs, strict=True)
        ],
    )


def input_keys(session: Session, job: Job) -> tuple[str, str]:
    """The store keys of the job's model and curve, from their input artifacts (slices of one
    blob when the two were committed together). LookupError naming a missing one."""
    keys = artifacts_repo.input_keys(session, job.id)
    names = (input_name("model", job.model_filename), input_name("curve", job.curve_filename))
    missing = [name for name in names if name not in keys]
    if missing:
        raise LookupError(f"job {job.id} has no artifact row for {', '.join(missing)}")
    return keys[names[0]], keys[names[1]]


# The registration's whole result (RegistrationResult.to_dict()); the keys that grow with the
# curve stay out of its row.
REGISTRATION_RESULT = "registration.json"
PER_POINT_KEYS = ("registered_curve",)
# The path summary's lists that grow with the curve: the artifact path.json has the whole
# summary, the row their counts.
PER_POINT_PATH_KEYS = ("outlier_indices",)


def registration_result(session: Session, store: ArtifactStore, job: Job) -> dict[str, Any]:
    """The job's registration result as the engine made it (RegistrationResult.to_dict()):
    read from its artifact; a job registered before the artifact existed keeps it in its row.
    Raises LookupError when the job has no registration."""
    if job.registration is None:
        raise LookupError(f"job {job.id} has no registration")
    row = artifacts_repo.get(session, job.id, REGISTRATION_RESULT)
    if row is None:
        return dict(job.registration.result)
    try:
        data: dict[str, Any] = json.loads(store.get(row.storage_key))
    except ArtifactNotFoundError as exc:
        raise LookupError(f"the bytes of {REGISTRATION_RESULT} are missing") from exc
    return data


@dataclass(frozen=True)
class RegistrationOutcome:
    """The columns of a ``registration_results`` row."""

    status: str  # ok | needs_review | failed
    reasons: list[str]
    mean_mm: float | None
    max_mm: float | None
    p95_mm: float | None
    inlier_fraction: float | None
    best_dz_mm: float | None
    trust: dict[str, Any]
    T_model_curve: list[list[float]]
    chosen_state: dict[str, Any]
    layers: list[dict[str, Any]]
    timings_s: dict[str, float]
    result: dict[str, Any]  # RegistrationResult.to_dict(): what the plan stage reads back

    @classmethod
    def from_result(cls, result: RegistrationResult) -> RegistrationOutcome:
        data = result.to_dict()
        return cls(
            status=result.status,
            reasons=list(result.reasons),
            mean_mm=float(result.scores.mean_mm),
            max_mm=float(result.scores.max_mm),
            p95_mm=float(result.scores.p95_mm),
            inlier_fraction=float(result.scores.inlier_fraction),
            best_dz_mm=float(result.best_dz_mm),
            trust=data["trust"],
            T_model_curve=data["T_model_curve"],
            chosen_state={"value": result.chosen_state},
            layers=data["layers"],
            timings_s={k: float(v) for k, v in result.timings_s.items()},
            result=data,
        )


@dataclass(frozen=True)
class PathOutcome:
    """What the path stage stores: its summary (JSON), module names (main first), the
    artifacts, and its own verdict (``ok`` | ``needs_review`` with reasons)."""

    summary: dict[str, Any]
    modules: list[str]
    artifacts: Sequence[EngineArtifact]
    status: str = "ok"
    reasons: tuple[str, ...] = ()

    @classmethod
    def from_result(cls, path: PathResult) -> PathOutcome:
        return cls(
            summary=json.loads(json.dumps(dict(path.summary), default=_json_default)),
            modules=[m.name for m in path.modules],
            artifacts=path.artifacts,
            status=path.status,
            reasons=tuple(path.reasons),
        )


def _json_default(value: Any) -> Any:
    # numpy scalars and arrays in the planner's summary
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def record_registration(
    session: Session,
    store: ArtifactStore,
    claim: Claim,
    outcome: RegistrationOutcome,
    artifacts: Iterable[EngineArtifact],
    *,
    elapsed_s: float,
    dispatch: messages.Dispatch,
    actor: str = "worker",
    plan_lease_s: float | None = None,
) -> Job | None:
    """Write the registration (one row per job: the summary), its artifacts (the whole
    result among them) and the next state in one transaction; then enqueue planning. None
    when this claim no longer owns the job.

    With ``plan_lease_s`` the plan stage is not enqueued but claimed for the caller in the
    same transaction, under a lease of that many seconds (:func:`plan_claim` gives it): the
    caller plans at once with the model and result it holds. If it dies, the lease runs out
    and the sweep sends the plan stage to another worker.
    """
    from aligner_engine.pipeline import Artifact as EngineArtifact

    job = _owned(session, claim)
    if job is None:
        return None
    whole = EngineArtifact(
        REGISTRATION_RESULT,
        "application/json",
        json.dumps(outcome.result, separators=(",", ":")).encode(),
    )
    session.add(
        RegistrationRecord(
            job_id=job.id,
            status=outcome.status,
            mean_mm=outcome.mean_mm,
            max_mm=outcome.max_mm,
            p95_mm=outcome.p95_mm,
            inlier_fraction=outcome.inlier_fraction,
            best_dz_mm=outcome.best_dz_mm,
            reasons=list(outcome.reasons),
            trust=outcome.trust,
            T_model_curve=outcome.T_model_curve,
            chosen_state=outcome.chosen_state,
            layers=outcome.layers,
            timings_s=outcome.timings_s,
            result={k: v for k, v in outcome.result.items() if k not in PER_POINT_KEYS},
        )
    )
    _store_artifacts(session, store, job, "registration", [*artifacts, whole])
    job.registration_status = outcome.status
    job.timings_s = {**job.timings_s, "registration": round(elapsed_s, 3)}
    if outcome.status == "failed":
        job.error_kind = "registration"
        job.error = "registration failed: " + "; ".join(outcome.reasons or ["no reason given"])
        transition(session, job, "failed", job.error, actor)
        session.commit()
        return job
    transition(session, job, "planning", f"registration {outcome.status}; planning the path", actor)
    now = utcnow()
    job.progress_stage = "plan"
    job.enqueued_at = now
    if plan_lease_s is not None:  # claimed here, as claim_stage would
        job.attempts = 1
        hold(job, now, plan_lease_s)
        session.commit()
        return job
    job.attempts = 0
    job.claim_token = None
    job.lease_expires_at = None
    session.commit()
    messages.send_plan(dispatch, job)
    return job


def plan_claim(job: Job) -> Claim | None:
    """The plan stage's claim that :func:`record_registration` handed to its caller; None
    when planning was enqueued (or the registration failed)."""
    if job.state != "planning" or job.claim_token is None:
        return None
    return Claim(job_id=job.id, token=job.claim_token, attempt=job.attempts)


def record_toolpath(
    session: Session,
    store: ArtifactStore,
    claim: Claim,
    path: PathOutcome,
    *,
    elapsed_s: float,
    dispatch: messages.Dispatch,
    actor: str = "worker",
) -> Job | None:
    """Store the path stage's outputs. The path's own verdict and the registration's decide
    whether an operator must look before the module may reach a robot."""
    job = _owned(session, claim)
    if job is None:
        return None
    job.path_status = path.status
    cycle = path.summary.get("cycle_time_s")
    n_points = path.summary.get("n_targets")
    session.add(
        ToolpathRecord(
            job_id=job.id,
            cycle_time_s=float(cycle) if isinstance(cycle, int | float) else None,
            n_points=int(n_points) if isinstance(n_points, int) else None,
            modules=list(path.modules),
            summary=_path_row_summary(path.summary),
        )
    )
    _store_artifacts(session, store, job, "toolpath", path.artifacts)
    job.timings_s = {**job.timings_s, "planning": round(elapsed_s, 3)}
    job.progress_pct = 100.0
    after = None
    review = []
    if job.registration_status == "needs_review":
        review.append("registration needs an operator's review")
    if path.status == "needs_review":
        why = f" ({', '.join(path.reasons)})" if path.reasons else ""
        review.append(f"path needs an operator's review{why}")
    if review:
        transition(session, job, "needs_review", "; ".join(review), actor)
    else:
        transition(session, job, "ready", "module built", actor)
        job.claim_token = None
        job.lease_expires_at = None
        after = transfers.ready_next(session, job, actor)
    session.commit()
    if after is not None:
        after(dispatch)
    return job


def _path_row_summary(summary: dict[str, Any]) -> dict[str, Any]:
    kept = {k: v for k, v in summary.items() if k not in PER_POINT_PATH_KEYS}
    for key in PER_POINT_PATH_KEYS:
        if isinstance(summary.get(key), list):
            kept["n_" + key.removesuffix("_indices") + "s"] = len(summary[key])
    return kept


def fail_stage(
    session: Session, claim: Claim, *, kind: str, message: str, actor: str = "worker"
) -> Job | None:
    """End the job `failed` with the message stored (engine input error, path failure...)."""
    job = _owned(session, claim)
    if job is None:
        return None
    job.error_kind = kind
    job.error = message
    transition(session, job, "failed", message, actor)
    session.commit()
    return job


def release_claim(session: Session, claim: Claim) -> None:
    """Give the stage back (transient error; the task retries later)."""
    job = _owned(session, claim)
    if job is None:
        return
    job.claim_token = None
    job.lease_expires_at = None
    session.commit()
