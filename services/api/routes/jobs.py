"""Jobs: submit (MES), read, events, artifacts, and the operator actions."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import StreamingResponse
from pydantic import ValidationError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from aligner_engine.io import CURVE_EXTENSIONS, MODEL_EXTENSIONS
from services.api.auth import Principal, require_role
from services.api.deps import ApiContext, get_context, get_session
from services.api.problems import ProblemError, problem_responses
from services.api.schemas import DecimalInt, EventOut, JobOut, JobPage, JobState, JobSubmission
from services.api.settings import ApiSettings
from services.api.uploads import FileCheck, ReceivedForm, receive_form
from services.common import egress
from services.common.models import Artifact, Job
from services.common.repositories import artifacts as artifacts_repo
from services.common.repositories import events as events_repo
from services.common.storage import ArtifactNotFoundError
from services.jobs import actions, submission
from services.jobs import repository as jobs_repo
from services.jobs.states import InvalidTransitionError, JobNotFoundError

router = APIRouter(prefix="/api/v1/jobs", tags=["jobs"])

# RFC 3339 date-time; query values are strings, so pydantic's number-as-timestamp is avoided.
DateTimeQuery = Query(
    max_length=40,
    pattern=r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}(:\d{2}(\.\d{1,6})?)?(Z|[+-]\d{2}:\d{2})?$",
    description="RFC 3339 date-time, e.g. 2026-12-14T08:00:00Z (no offset: UTC)",
)

any_role = require_role("mes", "operator", "admin")
operator = require_role("operator", "admin")
submitter = require_role("mes", "operator", "admin")

MEDIA_TYPES = {
    ".ply": "application/octet-stream",
    ".stl": "model/stl",
    ".obj": "model/obj",
    ".pcd": "application/octet-stream",
    ".xyz": "text/plain",
    ".csv": "text/csv",
    ".txt": "text/plain",
    ".json": "application/json",
    ".pts": "text/plain",
    ".3mf": "model/3mf",
}


def _file_check(allowed: tuple[str, ...]) -> FileCheck:
    """A check of a file part's name against the extensions the engine reads."""

    def check(field: str, filename: str) -> str:
        suffix = ("." + filename.rsplit(".", 1)[-1].lower()) if "." in filename else ""
        if suffix not in allowed:
            raise ProblemError(
                415,
                "unsupported-file-type",
                f"{field} file {filename!r} must be one of {', '.join(allowed)}",
            )
        return MEDIA_TYPES.get(suffix, "application/octet-stream")

    return check


_model_check = _file_check(MODEL_EXTENSIONS)
_curve_check = _file_check(CURVE_EXTENSIONS)


def served_media_type(row: Artifact) -> str:
    """What an artifact is served as: a submitted file as opaque bytes, whatever its name says.
    Its content is the client's: a CSV whose cells start with = + - @ runs as formulas in the
    spreadsheet a browser opens it with, markup in a "text" file renders."""
    return "application/octet-stream" if row.kind == "input" else row.media_type


def visible_job(session: Session, job_id: str, principal: Principal) -> Job:
    """The job, or 404 when it does not exist or the key may not see it."""
    job = jobs_repo.visible(session, job_id, principal.reads_only_own)
    if job is None:
        raise ProblemError(404, "job-not-found", f"no job {job_id}")
    return job


# Schemas the routes name but FastAPI does not see (the multipart body is read by hand): the
# app adds them to the document's components, so a generated client has a JobSubmission model.
OPENAPI_SCHEMAS = {"JobSubmission": JobSubmission.multipart_schema()}

SUBMIT_RESPONSES = {
    200: {"description": "A retried submission: the job created before", "model": JobOut},
    **problem_responses(400, 401, 403, 409, 413, 415, 422, 503),
}


@router.post(
    "",
    status_code=202,
    response_model=JobOut,
    responses=SUBMIT_RESPONSES,
    summary="Submit a job (model + trim line)",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {"schema": {"$ref": "#/components/schemas/JobSubmission"}}
            },
        }
    },
)
async def submit_job(
    request: Request,
    response: Response,
    principal: Annotated[Principal, Depends(submitter)],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
    idempotency_key: Annotated[
        str | None, Header(alias="Idempotency-Key", min_length=1, max_length=128)
    ] = None,
) -> JobOut:
    # The body is streamed into the store (services.api.uploads), not parsed by FastAPI: the
    # key is checked before any byte of it is read, and each byte is read and written once.
    # No database connection is held while the body streams in (the pool would run dry).
    await run_in_threadpool(session.close)
    form = await receive_form(
        request,
        ctx.store,
        file_fields={"model": _model_check, "curve": _curve_check},
        max_file_bytes=ctx.settings.max_upload_bytes,
        point_kinds={"model": "model", "curve": "curve"},
        limits=ctx.settings.input_limits,
    )
    try:
        fields = _validated(form)
        sub = submission.Submission(
            **fields.model_dump(), model=form.files["model"], curve=form.files["curve"]
        )
        # Every database call (and JobOut's relationship loads) off the event loop.
        job, created = await run_in_threadpool(
            _submit, session, sub, principal, idempotency_key, ctx
        )
    finally:
        form.discard()
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    if not created:
        response.status_code = 200
        response.headers["Idempotent-Replayed"] = "true"
    return job


def _validated(form: ReceivedForm) -> JobSubmission:
    """The text fields checked, and both files present; one 422 naming every problem."""
    errors: list[dict[str, object]] = []
    try:
        fields = JobSubmission.model_validate(form.fields)
    except ValidationError as exc:
        errors += [{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]
    for name in ("model", "curve"):
        if name not in form.files:
            errors.append({"type": "missing", "loc": ("body", name), "msg": "Field required"})
    if errors:
        raise RequestValidationError(errors)
    return fields


def _submit(
    session: Session,
    sub: submission.Submission,
    principal: Principal,
    idempotency_key: str | None,
    ctx: ApiContext,
) -> tuple[JobOut, bool]:
    if sub.callback_url is not None:
        refuse_callback_url(sub.callback_url, ctx.settings)
    try:
        job, created = submission.submit_job(
            session,
            ctx.store,
            sub,
            submitted_by=principal.key_id,
            actor=principal.actor,
            idempotency_key=idempotency_key,
            dispatch=ctx.dispatch,
        )
        return JobOut.of(job), created
    except submission.IdempotencyConflictError as exc:
        raise ProblemError(422, "idempotency-key-reused", str(exc)) from exc
    except submission.UnknownReferenceError as exc:
        raise ProblemError(422, "unknown-reference", str(exc)) from exc
    except submission.OrderClaimedError as exc:
        raise ProblemError(409, "order-submitted-by-another-key", str(exc)) from exc


def refuse_callback_url(url: str, settings: ApiSettings) -> None:
    """422 naming the rule when the service may not POST to ``url`` (see services.common.egress;
    checked again at each delivery)."""
    try:
        egress.check_url(url, settings.callback_policy)
    except egress.CallbackRefusedError as exc:
        raise ProblemError(
            422,
            "callback-url-refused",
            f"callback_url refused ({exc.rule}): {exc.detail}",
            errors=[{"field": "callback_url", "message": exc.detail, "type": exc.rule}],
        ) from exc


@router.get("", response_model=JobPage, responses=problem_responses(401, 403, 422))
def list_jobs(
    principal: Annotated[Principal, Depends(any_role)],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
    state: Annotated[list[JobState] | None, Query(description="repeat for several")] = None,
    order_id: Annotated[str | None, Query(max_length=64)] = None,
    case_id: Annotated[str | None, Query(max_length=64)] = None,
    controller: Annotated[str | None, Query(max_length=64)] = None,
    created_from: Annotated[str | None, DateTimeQuery] = None,
    created_to: Annotated[str | None, DateTimeQuery] = None,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
    limit: Annotated[DecimalInt | None, Query(ge=1, le=500)] = None,
) -> JobPage:
    try:
        flt = jobs_repo.JobFilter.of(
            state or (),
            order_id=order_id,
            case_id=case_id,
            controller=controller,
            created_from=created_from,
            created_to=created_to,
            submitted_by=principal.reads_only_own,
        )
    except jobs_repo.FilterError as exc:
        raise ProblemError(422, "invalid-request", str(exc)) from exc
    try:
        rows, next_cursor = jobs_repo.list_page(
            session, flt, limit=limit or ctx.settings.default_page_size, cursor=cursor
        )
    except ValueError as exc:
        raise ProblemError(422, "invalid-cursor", str(exc)) from exc
    return JobPage(items=[JobOut.of(j, detail=False) for j in rows], next_cursor=next_cursor)


@router.get("/{job_id}", response_model=JobOut, responses=problem_responses(401, 403, 404))
def get_job(
    job_id: str,
    principal: Annotated[Principal, Depends(any_role)],
    session: Annotated[Session, Depends(get_session)],
) -> JobOut:
    return JobOut.of(visible_job(session, job_id, principal))


@router.get(
    "/{job_id}/events", response_model=list[EventOut], responses=problem_responses(401, 403, 404)
)
def list_job_events(
    job_id: str,
    principal: Annotated[Principal, Depends(any_role)],
    session: Annotated[Session, Depends(get_session)],
) -> list[EventOut]:
    job = visible_job(session, job_id, principal)
    return [EventOut.of(e) for e in events_repo.for_job(session, job.id)]


@router.get(
    "/{job_id}/artifacts/{name}",
    response_class=Response,
    responses={
        200: {
            "description": "The artifact's bytes",
            "content": {"application/octet-stream": {"schema": {"type": "string"}}},
        },
        304: {"description": "Not modified (If-None-Match matched the ETag)"},
        **problem_responses(401, 403, 404),
    },
)
def get_artifact(
    job_id: str,
    name: str,
    principal: Annotated[Principal, Depends(any_role)],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Response:
    job = visible_job(session, job_id, principal)
    row = artifacts_repo.get(session, job.id, name)
    if row is None:
        raise ProblemError(404, "artifact-not-found", f"job {job_id} has no artifact {name!r}")
    etag = f'"{row.sha256}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=0, must-revalidate"}
    if if_none_match is not None and etag in [t.strip() for t in if_none_match.split(",")]:
        return Response(status_code=304, headers=headers)
    try:
        chunks = ctx.store.chunks(row.storage_key)
    except ArtifactNotFoundError as exc:
        raise ProblemError(
            404, "artifact-missing", f"the bytes of {name!r} are missing from the store"
        ) from exc
    headers["Content-Disposition"] = f'attachment; filename="{job.id}_{name}"'
    headers["Content-Length"] = str(row.size)
    headers["X-Content-Type-Options"] = "nosniff"
    # Streamed from the store (local file or S3 object): a large model is never held whole.
    return StreamingResponse(chunks, media_type=served_media_type(row), headers=headers)


ACTION_RESPONSES = problem_responses(401, 403, 404, 409)


def _action_route(name: str) -> None:
    """``POST /api/v1/jobs/{job_id}/{name}``: one operator action of the table."""
    action = actions.ACTIONS[name]

    def act(
        job_id: str,
        principal: Annotated[Principal, Depends(operator)],
        session: Annotated[Session, Depends(get_session)],
        ctx: Annotated[ApiContext, Depends(get_context)],
    ) -> JobOut:
        try:
            job = actions.perform(
                session, name, job_id, actor=principal.actor, dispatch=ctx.dispatch
            )
        except JobNotFoundError as exc:
            raise ProblemError(404, "job-not-found", str(exc)) from exc
        except InvalidTransitionError as exc:
            raise ProblemError(409, "invalid-state", str(exc)) from exc
        return JobOut.of(job)

    router.add_api_route(
        f"/{{job_id}}/{name}",
        act,
        methods=["POST"],
        name=f"{name}_job",
        summary=action.summary,
        response_model=JobOut,
        responses=ACTION_RESPONSES,
    )


for _name in actions.ACTIONS:
    _action_route(_name)
