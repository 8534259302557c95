"""Controller records, their connection tests, and upload history.

Admins register controllers and ask for a connection test; operators and admins read them; the
MES reads a job's uploads. The API never connects to a controller: a test is a gateway task
(``robot_gateway.check_controller``) whose result lands on the controller row, shown here
under ``check``. Credentials never appear here: a record names environment variables or a
secrets file, and the answers show only those names.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query
from pydantic import BaseModel
from sqlalchemy.orm import Session

from services.api.auth import TEST_CONTROLLER, Principal, require, require_role
from services.api.deps import ApiContext, get_context, get_session
from services.api.problems import ProblemError, problem_responses
from services.api.routes.jobs import visible_job
from services.api.schemas import DecimalInt
from services.common import controllers
from services.common.models import Controller, Upload
from services.common.repositories import uploads as uploads_repo

router = APIRouter(tags=["controllers"])
admin = require_role("admin")
staff = require_role("operator", "admin")
reader = require_role("mes", "operator", "admin")
ControllerName = Annotated[str, Path(min_length=1, max_length=64)]


class RemoteEntryOut(BaseModel):
    name: str
    size: int
    is_dir: bool


class ControllerCheckOut(BaseModel):
    """The last connection test: ``pending`` until the gateway has run it."""

    state: str  # pending | ok | failed
    requested_at: dt.datetime | None
    checked_at: dt.datetime | None
    controller_state: str | None = None
    execution_state: str | None = None
    operation_mode: str | None = None
    entries: list[RemoteEntryOut] = []
    error_kind: str | None = None
    error: str | None = None

    @classmethod
    def of(cls, row: Controller) -> ControllerCheckOut | None:
        if row.check_state is None:
            return None
        found: dict[str, Any] = dict(row.check_result or {}) if row.check_state != "pending" else {}
        found.pop("ok", None)
        return cls(
            state=row.check_state,
            requested_at=row.check_requested_at,
            checked_at=row.checked_at,
            **found,
        )


class ControllerOut(BaseModel):
    name: str
    protocol: str
    host: str
    port: int
    remote_dir: str
    rapid_task: str
    load_after_upload: bool
    tls_verify: str
    tls_fingerprint_sha256: str | None
    username_env: str | None
    password_env: str | None
    secrets_file: str | None
    connect_timeout_s: float
    io_timeout_s: float
    last_contact_at: dt.datetime | None
    created_at: dt.datetime
    check: ControllerCheckOut | None = None

    @classmethod
    def of(cls, row: Controller) -> ControllerOut:
        fields = {name: getattr(row, name) for name in cls.model_fields if name != "check"}
        return cls(check=ControllerCheckOut.of(row), **fields)


class UploadOut(BaseModel):
    id: int
    job_id: str
    controller: str
    attempt: int
    protocol: str
    remote_path: str | None
    sha256: str | None
    bytes: int | None
    started_at: dt.datetime
    finished_at: dt.datetime | None
    duration_s: float | None
    result: str | None
    error_kind: str | None
    error: str | None
    controller_answer: str | None

    @classmethod
    def of(cls, row: Upload, controller_name: str) -> UploadOut:
        fields = {name: getattr(row, name) for name in cls.model_fields if name != "controller"}
        return cls(controller=controller_name, **fields)


def _require(session: Session, name: str) -> Controller:
    try:
        return controllers.require_controller(session, name)
    except controllers.ControllerError as exc:
        raise ProblemError(404, "controller-not-found", str(exc)) from exc


@router.post(
    "/api/v1/controllers",
    status_code=201,
    response_model=ControllerOut,
    responses=problem_responses(401, 403, 409, 422),
)
def add_controller(
    body: controllers.ControllerSpec,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
) -> ControllerOut:
    rules = controllers.CredentialRules.of(ctx.settings)
    try:
        return ControllerOut.of(controllers.add_controller(session, body, rules))
    except controllers.CredentialRuleError as exc:
        raise ProblemError(422, "credential-source-refused", str(exc)) from exc
    except controllers.ControllerError as exc:
        raise ProblemError(409, "controller-exists", str(exc)) from exc


@router.get(
    "/api/v1/controllers", response_model=list[ControllerOut], responses=problem_responses(401, 403)
)
def list_controllers(
    _: Annotated[Principal, Depends(staff)],
    session: Annotated[Session, Depends(get_session)],
) -> list[ControllerOut]:
    return [ControllerOut.of(row) for row in controllers.all_controllers(session)]


@router.get(
    "/api/v1/controllers/{name}",
    response_model=ControllerOut,
    responses=problem_responses(401, 403, 404),
)
def get_controller(
    name: ControllerName,
    _: Annotated[Principal, Depends(staff)],
    session: Annotated[Session, Depends(get_session)],
) -> ControllerOut:
    return ControllerOut.of(_require(session, name))


@router.get(
    "/api/v1/controllers/{name}/uploads",
    response_model=list[UploadOut],
    responses=problem_responses(401, 403, 404),
)
def list_controller_uploads(
    name: ControllerName,
    _: Annotated[Principal, Depends(staff)],
    session: Annotated[Session, Depends(get_session)],
    limit: Annotated[DecimalInt, Query(ge=1, le=1000)] = 100,
) -> list[UploadOut]:
    row = _require(session, name)
    return [UploadOut.of(u, row.name) for u in uploads_repo.for_controller(session, row.id, limit)]


@router.post(
    "/api/v1/controllers/{name}/test",
    status_code=202,
    response_model=ControllerOut,
    responses=problem_responses(401, 403, 404),
    summary="Ask the gateway to test the connection; the result appears under `check`",
)
def test_controller(
    name: ControllerName,
    _: Annotated[Principal, Depends(require(TEST_CONTROLLER))],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
) -> ControllerOut:
    _require(session, name)
    return ControllerOut.of(controllers.request_check(session, name, dispatch=ctx.dispatch))


@router.get(
    "/api/v1/jobs/{job_id}/uploads",
    response_model=list[UploadOut],
    responses=problem_responses(401, 403, 404),
)
def list_job_uploads(
    job_id: Annotated[str, Path(min_length=1, max_length=32)],
    principal: Annotated[Principal, Depends(reader)],
    session: Annotated[Session, Depends(get_session)],
) -> list[UploadOut]:
    visible_job(session, job_id, principal)
    names = {c.id: c.name for c in controllers.all_controllers(session)}
    return [
        UploadOut.of(u, names.get(u.controller_id, "?"))
        for u in uploads_repo.for_job(session, job_id)
    ]
