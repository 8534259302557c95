"""Login, session cookie, CSRF and logout of the dashboard."""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from urllib.parse import unquote

import pytest
from fastapi.testclient import TestClient
from httpx import Response
from itsdangerous import URLSafeTimedSerializer
from sqlalchemy import select, update

from services.api.app import create_app
from services.api.dashboard.session import LOGIN_CSRF_COOKIE, LOGIN_REFUSED, SESSION_COOKIE
from services.api.settings import DEV_SESSION_SECRET, ApiSettings
from services.common import keys as keys_service
from services.common.models import ApiKey, DashboardSession, utcnow
from services.common.repositories import keys as keys_repo
from services.common.settings import DEV_WEBHOOK_SECRET
from tests.services.api.dashboard.conftest import Dash, csrf_of

SESSION_SALT = "aligner-dashboard-session"


def test_unauthenticated_page_redirects_to_login_and_back(dash: Dash) -> None:
    response = dash.client.get("/dashboard/jobs?state=failed", follow_redirects=False)
    assert response.status_code == 303
    assert unquote(response.headers["location"]) == "/login?next=/dashboard/jobs?state=failed"
    # After signing in, the operator lands on the page asked for.
    key = dash.key()
    token = csrf_of(dash.client.get("/login").text)
    back = dash.client.post(
        "/login",
        data={"api_key": key, "csrf_token": token, "next": "/dashboard/jobs?state=failed"},
        follow_redirects=False,
    )
    assert back.status_code == 303
    assert back.headers["location"] == "/dashboard/jobs?state=failed"
    assert SESSION_COOKIE in back.cookies
    cookie = back.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie


def test_every_dashboard_endpoint_needs_a_session(dash: Dash) -> None:
    for path in ("/dashboard/jobs", "/dashboard/controllers", "/dashboard/jobs/J1",
                 "/dashboard/jobs/J1/scene.json", "/dashboard/jobs/retry-failed"):  # fmt: skip
        assert dash.client.get(path, follow_redirects=False).status_code == 303, path
    # Scripts get a 401 instead of a redirect they cannot follow.
    live = dash.client.get("/dashboard/jobs/live", headers={"Accept": "application/json"})
    assert live.status_code == 401
    assert (
        dash.client.post("/dashboard/jobs/J1/actions/retry", follow_redirects=False).status_code
        == 303
    )


def test_an_api_key_header_does_not_open_the_dashboard(dash: Dash) -> None:
    response = dash.client.get(
        "/dashboard/jobs", headers={"X-API-Key": dash.key()}, follow_redirects=False
    )
    assert response.status_code == 303


def test_every_refused_key_gets_the_same_answer(dash: Dash) -> None:
    token = csrf_of(dash.client.get("/login").text)
    revoked = dash.key("operator", "gone")
    with dash.sessions() as s:
        row = keys_service.authenticate(s, revoked)
        assert row is not None
        keys_service.revoke_key(s, row.id)
    answers = set()
    for key in (
        dash.key("mes", "erp"),  # a valid key, of a role that may not sign in
        revoked,
        "alk_000000000000_" + "x" * 43,
        "not a key",
    ):
        response = dash.client.post("/login", data={"api_key": key, "csrf_token": token})
        assert response.status_code == 403
        assert LOGIN_REFUSED in response.text
        assert SESSION_COOKIE not in dash.client.cookies
        answers.add(re.sub(r'(value|nonce)="[^"]*"', "", response.text))
    assert len(answers) == 1  # nothing tells a valid MES key from a wrong one


def test_failed_sign_ins_are_limited_per_address_and_per_key(db_url: str, tmp_path: Path) -> None:
    settings = ApiSettings(
        data_dir=tmp_path / "data",
        database_url=db_url,
        run_sweeper=False,
        login_failures_per_address=3,
        login_failures_per_key=2,
        login_failure_window_s=60,
    )
    app = create_app(settings)

    def attempt(client: TestClient, key: str) -> Response:
        token = csrf_of(client.get("/login").text)
        return client.post(
            "/login", data={"api_key": key, "csrf_token": token}, follow_redirects=False
        )

    with app.state.context.sessions() as s:
        _, good = keys_service.create_key(s, name="ann", role="operator")
        _, other = keys_service.create_key(s, name="bob", role="operator")
    good_id = good.split("_")[1]
    wrong_secret = f"alk_{good_id}_{'x' * 43}"
    with (
        TestClient(app, client=("10.0.0.1", 5000)) as one,
        TestClient(app, client=("10.0.0.2", 5000)) as two,
        TestClient(app, client=("10.0.0.3", 5000)) as three,
    ):
        # Per address: 3 failures, then even a good key waits (guessing is slowed).
        for _ in range(3):
            assert attempt(one, "not a key").status_code == 403
        limited = attempt(one, other)
        assert limited.status_code == 429 and "too many refused sign-ins" in limited.text
        assert 1 <= int(limited.headers["retry-after"]) <= 60
        assert SESSION_COOKIE not in one.cookies
        # Per key id, from several addresses: 2 failures lock that key's id, not others.
        assert attempt(two, wrong_secret).status_code == 403
        assert attempt(three, wrong_secret).status_code == 403
        assert attempt(two, good).status_code == 429
        assert attempt(two, other).status_code == 303


def test_logout_revokes_the_session_on_the_server(dash: Dash) -> None:
    csrf = dash.login()
    copied = dash.client.cookies[SESSION_COOKIE]
    out = dash.client.post("/logout", data={"csrf_token": csrf}, follow_redirects=False)
    assert out.status_code == 303
    # A copy of the cookie taken before signing out (another tab, a stolen one) is refused.
    dash.client.cookies.set(SESSION_COOKIE, copied)
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 303
    with dash.sessions() as s:
        (stored,) = s.scalars(select(DashboardSession)).all()
        assert stored.revoked_at is not None


def test_a_cookie_forged_with_the_published_dev_secret_is_refused(dash: Dash) -> None:
    """The app as `aligner serve` builds it when no secret is configured."""
    dash.login(dash.key("admin", "root"))
    real = dash.client.cookies[SESSION_COOKIE]
    payload = URLSafeTimedSerializer("unused", salt=SESSION_SALT).loads_unsafe(real)[1]
    assert isinstance(payload, dict) and "s" in payload

    def signed_with(secret: str) -> str:
        return URLSafeTimedSerializer(secret, salt=SESSION_SALT).dumps(payload)

    for forged in (signed_with(DEV_SESSION_SECRET), signed_with(DEV_WEBHOOK_SECRET)):
        dash.client.cookies.set(SESSION_COOKIE, forged)
        assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 303
    # Signed with the data directory's own secret the same payload is a session: the forgery
    # above failed on its key alone.
    settings = dash.app.state.settings
    own = (settings.data_dir / "secrets" / "session").read_text().strip()
    assert settings.session_secret.get_secret_value() == own
    dash.client.cookies.set(SESSION_COOKIE, signed_with(own))
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 200


def test_use_of_a_key_is_recorded_at_most_once_a_minute(
    dash: Dash, monkeypatch: pytest.MonkeyPatch
) -> None:
    key = dash.key()
    with dash.sessions() as s:
        assert s.scalars(select(ApiKey.last_used_at)).one() is None
    dash.login(key)
    with dash.sessions() as s:
        first = s.scalars(select(ApiKey.last_used_at)).one()
    assert first is not None and utcnow() - first < dt.timedelta(seconds=30)
    writes: list[str] = []
    real_mark = keys_repo.mark_used
    monkeypatch.setattr(
        keys_repo, "mark_used", lambda *a, **k: writes.append("w") or real_mark(*a, **k)
    )
    for _ in range(5):
        assert dash.client.get("/dashboard/jobs").status_code == 200
    assert writes == []  # within the minute: no write per request
    with dash.sessions() as s:
        s.execute(update(ApiKey).values(last_used_at=first - dt.timedelta(minutes=2)))
        s.commit()
    assert dash.client.get("/dashboard/jobs").status_code == 200
    assert dash.client.get("/dashboard/jobs").status_code == 200
    assert writes == ["w"]
    with dash.sessions() as s:
        assert s.scalars(select(ApiKey.last_used_at)).one() >= first


def test_admin_key_signs_in(dash: Dash) -> None:
    dash.login(dash.key("admin", "root"))
    page = dash.client.get("/dashboard/jobs")
    assert page.status_code == 200
    assert "root (admin)" in page.text


def test_login_form_needs_its_csrf_cookie(dash: Dash) -> None:
    key = dash.key()
    token = csrf_of(dash.client.get("/login").text)
    # A cross-site form post carries no token, or a token without the matching cookie.
    assert dash.client.post("/login", data={"api_key": key}).status_code == 403
    dash.client.cookies.delete(LOGIN_CSRF_COOKIE, path="/login")
    refused = dash.client.post("/login", data={"api_key": key, "csrf_token": token})
    assert refused.status_code == 403
    assert SESSION_COOKIE not in dash.client.cookies


def test_next_cannot_leave_the_site(dash: Dash) -> None:
    key = dash.key()
    for target in ("//evil.example/x", "https://evil.example/", "/\\evil.example"):
        dash.client.cookies.clear()
        token = csrf_of(dash.client.get("/login").text)
        response = dash.client.post(
            "/login",
            data={"api_key": key, "csrf_token": token, "next": target},
            follow_redirects=False,
        )
        assert response.headers["location"] == "/dashboard/jobs", target


def test_logout_needs_csrf_and_ends_the_session(dash: Dash) -> None:
    csrf = dash.login()
    refused = dash.client.post("/logout", follow_redirects=False)
    assert refused.status_code == 403
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 200
    out = dash.client.post("/logout", data={"csrf_token": csrf}, follow_redirects=False)
    assert out.status_code == 303 and out.headers["location"] == "/login"
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 303


def test_revoked_key_ends_its_sessions(dash: Dash) -> None:
    key = dash.key()
    dash.login(key)
    with dash.sessions() as s:
        row = keys_service.authenticate(s, key)
        assert row is not None
        keys_service.revoke_key(s, row.id)
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 303


def test_tampered_cookie_is_ignored(dash: Dash) -> None:
    dash.login()
    value = dash.client.cookies[SESSION_COOKIE]
    dash.client.cookies.set(SESSION_COOKIE, value[:-2] + ("AA" if value[-2:] != "AA" else "BB"))
    assert dash.client.get("/dashboard/jobs", follow_redirects=False).status_code == 303


def test_pages_forbid_framing_and_foreign_scripts(dash: Dash) -> None:
    dash.login()
    policy = dash.client.get("/dashboard/jobs").headers["content-security-policy"]
    assert "frame-ancestors 'none'" in policy
    assert "script-src 'self' 'nonce-" in policy
