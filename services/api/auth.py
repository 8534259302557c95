"""API-key authentication: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``.

``require_role(*roles)`` is a dependency returning the authenticated :class:`Principal`; 401
without a valid key, 403 when the key's role is not allowed. An action both the REST API and
the dashboard offer is a :class:`Permission`: one check serves both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from services.api.deps import get_session
from services.api.problems import ProblemError
from services.common import keys as keys_service

_bearer = HTTPBearer(auto_error=False, description="API key as a bearer token")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key")


@dataclass(frozen=True)
class Principal:
    key_id: str
    name: str
    role: str

    @property
    def actor(self) -> str:
        return f"{self.role}:{self.name}"

    @property
    def reads_only_own(self) -> str | None:
        """The submitter whose jobs alone this key may read (an MES key: its own), or None
        (operators and admins read every job)."""
        return self.key_id if self.role == "mes" else None


@dataclass(frozen=True)
class Permission:
    """Who may do ``action``: the REST route requires it (``require(permission)``) and the
    dashboard asks it (``allows``) before offering or doing the same thing."""

    action: str
    roles: frozenset[str]

    def allows(self, principal: Principal) -> bool:
        return principal.role in self.roles

    def refusal(self, principal: Principal) -> str:
        return (
            f"role {principal.role!r} may not {self.action} "
            f"(needs {' or '.join(sorted(self.roles))})"
        )


# Connecting to a controller sends it the robot credentials: admins only.
TEST_CONTROLLER = Permission("ask for a controller connection test", frozenset({"admin"}))


def _principal(
    request: Request,
    session: Annotated[Session, Depends(get_session)],
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    api_key: Annotated[str | None, Depends(_api_key)],
) -> Principal:
    presented = bearer.credentials if bearer is not None else api_key
    if not presented:
        raise ProblemError(
            401,
            "unauthenticated",
            "an API key is required (Authorization: Bearer <key> or X-API-Key)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    row = keys_service.authenticate(session, presented)
    if row is None:
        raise ProblemError(
            401,
            "unauthenticated",
            "the API key is not valid or was revoked",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return Principal(key_id=row.id, name=row.name, role=row.role)


def require_role(*roles: str) -> Callable[..., Principal]:
    return require(Permission("do this", frozenset(roles)))


def require(permission: Permission) -> Callable[..., Principal]:
    def dependency(principal: Annotated[Principal, Depends(_principal)]) -> Principal:
        if not permission.allows(principal):
            raise ProblemError(403, "forbidden", permission.refusal(principal))
        return principal

    return dependency
