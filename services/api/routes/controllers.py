"""Controller records and upload history (robot gateway, issue 5).

Admins register and test controllers; operators and admins read them; the MES reads a job's
uploads. Credentials never appear here: a record names environment variables or a secrets
file, and the answers show only those names.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query
from pydantic import BaseModel
from sqlalchemy.orm import Session

from services.api.auth import Principal, require_role
from services.api.deps import get_session
from services.api.problems import ProblemError, problem_responses
from services.api.routes.jobs import visible_job
from services.common.models import Controller, Upload
from services.common.repositories import uploads as uploads_repo
from services.robot_gateway import service

router = APIRouter(tags=["controllers"])
admin = require_role("admin")
staff = require_role("operator", "admin")
reader = require_role("mes", "operator", "admin")
ControllerName = Annotated[str, Path(min_length=1, max_length=64)]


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

    @classmethod
    def of(cls, row: Controller) -> ControllerOut:
        return cls.model_validate(row, from_attributes=True)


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


class RemoteEntryOut(BaseModel):
    name: str
    size: int
    is_dir: bool


class ControllerTestOut(BaseModel):
    ok: bool
    controller_state: str | None = None
    execution_state: str | None = None
    entries: list[RemoteEntryOut] = []
    error_kind: str | None = None
    error: str | None = None


def _require(session: Session, name: str) -> Controller:
    try:
        return service.require_controller(session, name)
    except service.ControllerError as exc:
        raise ProblemError(404, "controller-not-found", str(exc)) from exc


@router.post(
    "/api/v1/controllers",
    status_code=201,
    response_model=ControllerOut,
    responses=problem_responses(401, 403, 409, 422),
)
def add_controller(
    body: service.ControllerSpec,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> ControllerOut:
    try:
        return ControllerOut.of(service.add_controller(session, body))
    except service.ControllerError as exc:
        raise ProblemError(409, "controller-exists", str(exc)) from exc


@router.get(
    "/api/v1/controllers", response_model=list[ControllerOut], responses=problem_responses(401, 403)
)
def list_controllers(
    _: Annotated[Principal, Depends(staff)],
    session: Annotated[Session, Depends(get_session)],
) -> list[ControllerOut]:
    from services.common.repositories import controllers as controllers_repo

    return [ControllerOut.of(row) for row in controllers_repo.all_controllers(session)]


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
def controller_uploads(
    name: ControllerName,
    _: Annotated[Principal, Depends(staff)],
    session: Annotated[Session, Depends(get_session)],
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> list[UploadOut]:
    row = _require(session, name)
    return [UploadOut.of(u, row.name) for u in uploads_repo.for_controller(session, row.id, limit)]


@router.post(
    "/api/v1/controllers/{name}/test",
    response_model=ControllerTestOut,
    responses=problem_responses(401, 403, 404),
)
def test_controller(
    name: ControllerName,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> ControllerTestOut:
    _require(session, name)
    check = service.check_controller(session, name)
    return ControllerTestOut(
        ok=check.ok,
        controller_state=check.status.controller_state if check.status else None,
        execution_state=check.status.execution_state if check.status else None,
        entries=[RemoteEntryOut(name=e.name, size=e.size, is_dir=e.is_dir) for e in check.entries],
        error_kind=check.error_kind,
        error=check.error,
    )


@router.get(
    "/api/v1/jobs/{job_id}/uploads",
    response_model=list[UploadOut],
    responses=problem_responses(401, 403, 404),
)
def job_uploads(
    job_id: Annotated[str, Path(min_length=1, max_length=32)],
    principal: Annotated[Principal, Depends(reader)],
    session: Annotated[Session, Depends(get_session)],
) -> list[UploadOut]:
    visible_job(session, job_id, principal)
    names = {c.id: c.name for c in _controllers(session)}
    return [
        UploadOut.of(u, names.get(u.controller_id, "?"))
        for u in uploads_repo.for_job(session, job_id)
    ]


def _controllers(session: Session) -> list[Controller]:
    from services.common.repositories import controllers as controllers_repo

    return controllers_repo.all_controllers(session)
