"""Login, session cookie, CSRF and logout of the dashboard."""

from __future__ import annotations

from urllib.parse import unquote

from services.api.dashboard.session import LOGIN_CSRF_COOKIE, SESSION_COOKIE
from services.common import keys as keys_service
from tests.services.api.dashboard.conftest import Dash, csrf_of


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


def test_mes_and_bad_keys_are_refused(dash: Dash) -> None:
    token = csrf_of(dash.client.get("/login").text)
    for key, message in (
        (dash.key("mes", "erp"), "a mes key cannot sign in to the dashboard"),
        ("alk_000000000000_" + "x" * 43, "that API key is not valid or was revoked"),
        ("not a key", "that API key is not valid or was revoked"),
    ):
        response = dash.client.post("/login", data={"api_key": key, "csrf_token": token})
        assert response.status_code == 403
        assert message in response.text
        assert SESSION_COOKIE not in dash.client.cookies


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
