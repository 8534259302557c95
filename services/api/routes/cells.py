"""Cell profiles (admin writes, everyone reads)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response
from sqlalchemy.orm import Session

from services.api.auth import Principal, require_role
from services.api.deps import get_session
from services.api.problems import ProblemError, problem_responses
from services.api.schemas import CellIn, CellOut
from services.common import cells as cells_service
from services.common.repositories import cells as cells_repo

router = APIRouter(prefix="/api/v1/cells", tags=["cells"])
admin = require_role("admin")
reader = require_role("mes", "operator", "admin")
CellName = Annotated[str, Path(min_length=1, max_length=64)]


@router.put(
    "/{name}",
    response_model=CellOut,
    responses={
        201: {"model": CellOut, "description": "Created"},
        **problem_responses(401, 403, 422),
    },
)
def put_cell(
    name: CellName,
    body: CellIn,
    response: Response,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> CellOut:
    try:
        row, created = cells_service.upsert_cell(
            session, name=name, filename=body.filename, content=body.content
        )
    except cells_service.CellProfileError as exc:
        raise ProblemError(422, "invalid-cell-profile", str(exc)) from exc
    if created:
        response.status_code = 201
    return CellOut.of(row)


@router.get("", response_model=list[CellOut], responses=problem_responses(401, 403))
def list_cells(
    _: Annotated[Principal, Depends(reader)],
    session: Annotated[Session, Depends(get_session)],
) -> list[CellOut]:
    return [CellOut.of(c) for c in cells_repo.all_cells(session)]


@router.get("/{name}", response_model=CellOut, responses=problem_responses(401, 403, 404))
def get_cell(
    name: CellName,
    _: Annotated[Principal, Depends(reader)],
    session: Annotated[Session, Depends(get_session)],
) -> CellOut:
    row = cells_repo.get(session, name)
    if row is None:
        raise ProblemError(404, "cell-not-found", f"no cell {name!r}")
    return CellOut.of(row)
