"""API keys (admin): create (the key and its webhook secret are shown once), list, revoke, and
rotate the webhook secret (two valid secrets until the rotation is finished)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from sqlalchemy.orm import Session

from services.api.auth import Principal, require_role
from services.api.deps import ApiContext, get_context, get_session
from services.api.problems import ProblemError, problem_responses
from services.api.schemas import KeyCreate, KeyCreated, KeyOut, WebhookSecretRotated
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
    ctx: Annotated[ApiContext, Depends(get_context)],
) -> KeyCreated:
    webhook_secret = keys_service.new_webhook_secret()
    try:
        row, key = keys_service.create_key(
            session,
            name=body.name,
            role=body.role,
            sealed_webhook_secret=ctx.settings.webhook_secret_box.seal(webhook_secret),
        )
    except keys_service.KeyRequestError as exc:
        raise ProblemError(422, "invalid-key-request", str(exc)) from exc
    return KeyCreated(**KeyOut.of(row).model_dump(), key=key, webhook_secret=webhook_secret)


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


@router.post(
    "/{key_id}/webhook-secret/rotate",
    response_model=WebhookSecretRotated,
    responses=problem_responses(401, 403, 404, 409),
    summary="Start a webhook secret rotation: a new secret, the previous one still signs",
)
def rotate_webhook_secret(
    key_id: str,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
    ctx: Annotated[ApiContext, Depends(get_context)],
) -> WebhookSecretRotated:
    try:
        row, secret = keys_service.rotate_webhook_secret(
            session, key_id, ctx.settings.webhook_secret_box
        )
    except keys_service.KeyRequestError as exc:
        raise _rotation_problem(exc) from exc
    return WebhookSecretRotated(**KeyOut.of(row).model_dump(), webhook_secret=secret)


@router.post(
    "/{key_id}/webhook-secret/finish-rotation",
    response_model=KeyOut,
    responses=problem_responses(401, 403, 404, 409),
    summary="Finish a webhook secret rotation: only the new secret signs",
)
def finish_webhook_secret_rotation(
    key_id: str,
    _: Annotated[Principal, Depends(admin)],
    session: Annotated[Session, Depends(get_session)],
) -> KeyOut:
    try:
        row = keys_service.finish_webhook_rotation(session, key_id)
    except keys_service.KeyRequestError as exc:
        raise _rotation_problem(exc) from exc
    return KeyOut.of(row)


def _rotation_problem(exc: keys_service.KeyRequestError) -> ProblemError:
    if isinstance(exc, keys_service.KeyNotFoundError):
        return ProblemError(404, "key-not-found", str(exc))
    return ProblemError(409, "webhook-rotation-conflict", str(exc))
