"""Dashboard login: an operator or admin API key exchanged for a signed session cookie.

- The cookie holds a session id and a per-session CSRF token, signed and time-stamped with
  itsdangerous; it is HttpOnly and SameSite=Strict. The session row (``dashboard_sessions``)
  and its key row are checked on every request: signing out revokes the row, so a copy of
  the cookie stops working too; revoking the key ends its sessions at once.
- One message for every refused sign-in (unknown, revoked or MES key alike): the login page
  tells a caller nothing about a key. Failures are limited per address and key id
  (:mod:`services.api.dashboard.login_guard`).
- Every form post carries the CSRF token (hidden field ``csrf_token`` or header
  ``X-CSRF-Token``); the login form itself is protected by a signed double-submit cookie.
- MES keys are refused: machines submit jobs, people operate the dashboard.
"""

from __future__ import annotations

import datetime as dt
import functools
import hmac
import secrets
from dataclasses import dataclass
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, HTTPException, Request, Response
from itsdangerous import BadSignature, URLSafeTimedSerializer
from sqlalchemy.orm import Session

from services.api.auth import Principal
from services.api.deps import get_context, get_session
from services.common import keys as keys_service
from services.common.models import DashboardSession, utcnow
from services.common.repositories import keys as keys_repo

SESSION_COOKIE = "aligner_session"
LOGIN_CSRF_COOKIE = "aligner_login_csrf"
# A shift plus some: operators sign in again each day.
SESSION_MAX_AGE_S = 12 * 3600
LOGIN_CSRF_MAX_AGE_S = 3600
DASHBOARD_ROLES = frozenset({"operator", "admin"})
CSRF_FIELD = "csrf_token"
CSRF_HEADER = "X-CSRF-Token"


LOGIN_REFUSED = "sign-in refused: paste a valid operator or admin API key"


class LoginRefusedError(Exception):
    """The presented key cannot open a dashboard session (the login page says LOGIN_REFUSED,
    whatever the reason)."""


@dataclass(frozen=True)
class DashboardUser:
    principal: Principal
    csrf: str
    session_id: str

    @property
    def actor(self) -> str:
        return self.principal.actor


def _secret(request: Request) -> str:
    """The key that signs session cookies and CSRF tokens (ApiSettings.session_secret)."""
    secret = get_context(request).settings.session_secret
    assert secret is not None  # the data dir's own key in dev mode; required in production
    return secret.get_secret_value()


@functools.lru_cache(maxsize=8)
def _serializer(secret: str, salt: str) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(secret, salt=salt)


def _session_serializer(request: Request) -> URLSafeTimedSerializer:
    return _serializer(_secret(request), "aligner-dashboard-session")


def _login_serializer(request: Request) -> URLSafeTimedSerializer:
    return _serializer(_secret(request), "aligner-dashboard-login")


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def safe_next(target: str | None) -> str:
    """Only a local path may follow the login (no open redirect to another site)."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/dashboard/jobs"
    return target


def login_csrf(request: Request) -> tuple[str, str | None]:
    """The login form's CSRF token, and the signed cookie value to set (None: the browser's
    cookie still holds a good one)."""
    raw = request.cookies.get(LOGIN_CSRF_COOKIE)
    if raw:
        try:
            return str(_login_serializer(request).loads(raw, max_age=LOGIN_CSRF_MAX_AGE_S)), None
        except BadSignature:
            pass
    token = secrets.token_urlsafe(24)
    return token, _login_serializer(request).dumps(token)


def set_login_csrf_cookie(request: Request, response: Response, value: str) -> None:
    response.set_cookie(
        LOGIN_CSRF_COOKIE,
        value,
        max_age=LOGIN_CSRF_MAX_AGE_S,
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/login",
    )


def check_login_csrf(request: Request, presented: str | None) -> None:
    raw = request.cookies.get(LOGIN_CSRF_COOKIE)
    try:
        expected = str(_login_serializer(request).loads(raw or "", max_age=LOGIN_CSRF_MAX_AGE_S))
    except BadSignature:
        expected = ""
    if not expected or not presented or not hmac.compare_digest(expected, presented):
        raise HTTPException(403, "the login form expired or was not sent by this site; reload")


def open_session(session: Session, request: Request, response: Response, api_key: str) -> None:
    """Check the key, store a new session and set its cookie. Raises LoginRefusedError."""
    row = keys_service.authenticate(session, api_key)
    if row is None or row.role not in DASHBOARD_ROLES:
        raise LoginRefusedError(LOGIN_REFUSED)
    now = utcnow()
    keys_repo.delete_expired_sessions(session, now)
    stored = DashboardSession(
        id=secrets.token_urlsafe(32),
        key_id=row.id,
        created_at=now,
        expires_at=now + dt.timedelta(seconds=SESSION_MAX_AGE_S),
    )
    session.add(stored)
    session.commit()
    token = _session_serializer(request).dumps({"s": stored.id, "c": secrets.token_urlsafe(24)})
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=SESSION_MAX_AGE_S,
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/",
    )
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/login")


def close_session(session: Session, user: DashboardUser, response: Response) -> None:
    """Revoke the session on the server (every copy of its cookie) and drop the cookie."""
    stored = keys_repo.dashboard_session(session, user.session_id)
    if stored is not None and stored.revoked_at is None:
        stored.revoked_at = utcnow()
        session.commit()
    response.delete_cookie(SESSION_COOKIE, path="/")


def read_user(session: Session, request: Request) -> DashboardUser | None:
    """The signed-in user, or None (no cookie, bad signature, expired or revoked session,
    key revoked, role)."""
    raw = request.cookies.get(SESSION_COOKIE)
    if not raw:
        return None
    try:
        data = _session_serializer(request).loads(raw, max_age=SESSION_MAX_AGE_S)
    except BadSignature:
        return None
    if not isinstance(data, dict) or not isinstance(data.get("s"), str):
        return None
    stored = keys_repo.dashboard_session(session, data["s"])
    if stored is None or stored.revoked_at is not None or stored.expires_at <= utcnow():
        return None
    row = keys_repo.get(session, stored.key_id)
    if row is None or row.revoked_at is not None or row.role not in DASHBOARD_ROLES:
        return None
    keys_service.note_use(session, row)
    principal = Principal(key_id=row.id, name=row.name, role=row.role)
    return DashboardUser(principal, str(data["c"]), stored.id)


def login_redirect(request: Request) -> HTTPException:
    """303 to the login page, coming back here afterwards (pages); 401 for fetch() calls."""
    if request.headers.get("accept", "").startswith("application/json"):
        return HTTPException(401, "sign in again: the dashboard session ended")
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return HTTPException(303, "sign in first", headers={"Location": f"/login?next={quote(target)}"})


def current_user(
    request: Request, session: Annotated[Session, Depends(get_session)]
) -> DashboardUser:
    user = read_user(session, request)
    if user is None:
        raise login_redirect(request)
    return user


def check_csrf(request: Request, user: DashboardUser, form_token: str | None) -> None:
    """Refuse a post whose CSRF token (form field or header) is not this session's."""
    presented = form_token or request.headers.get(CSRF_HEADER)
    if not presented or not hmac.compare_digest(presented, user.csrf):
        raise HTTPException(403, "CSRF token missing or wrong; reload the page and try again")


NOTICE_MAX_AGE_S = 300


def sign_notice(request: Request, text: str) -> str:
    """A result message for the next page's URL, signed so that a crafted link cannot make
    the dashboard show words it did not write."""
    return _serializer(_secret(request), "aligner-dashboard-notice").dumps(text)


def read_notice(request: Request, token: str | None) -> str | None:
    if not token:
        return None
    try:
        text = _serializer(_secret(request), "aligner-dashboard-notice").loads(
            token, max_age=NOTICE_MAX_AGE_S
        )
    except BadSignature:
        return None
    return str(text)
