"""API keys (admin): create (the key is shown once), list, revoke."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from sqlalchemy.orm import Session

from services.api.auth import Principal, require_role
from services.api.deps import get_session
from services.api.problems import ProblemError, problem_responses
from services.api.schemas import KeyCreate, KeyCreated, KeyOut
from services.common import keys as keys_service
from services.common.repositories import keys as keys_repo

router = APIRouter(prefix="/api/v1/keys", tags=["keys"])
admin = require_role("admin")


@router.post(
    "", status_code=201, response_model=KeyCreated, responses=problem_responses(401, 403, 422)
)
def create_key(
    body: KeyCreate,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> KeyCreated:
    try:
        row, key = keys_service.create_key(session, name=body.name, role=body.role)
    except keys_service.KeyRequestError as exc:
        raise ProblemError(422, "invalid-key-request", str(exc)) from exc
    return KeyCreated(**KeyOut.of(row).model_dump(), key=key)


@router.get("", response_model=list[KeyOut], responses=problem_responses(401, 403))
def list_keys(
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> list[KeyOut]:
    return [KeyOut.of(k) for k in keys_repo.all_keys(session)]


@router.delete("/{key_id}", response_model=KeyOut, responses=problem_responses(401, 403, 404))
def revoke_key(
    key_id: str,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> KeyOut:
    row = keys_service.revoke_key(session, key_id)
    if row is None:
        raise ProblemError(404, "key-not-found", f"no key {key_id}")
    return KeyOut.of(row)
