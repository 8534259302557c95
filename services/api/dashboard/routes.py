"""The dashboard's pages and the small JSON/HTML endpoints its scripts poll.

Pages are Jinja2 templates rendered here; scripts only fetch fragments the same templates
render, so a row looks the same when first served and when updated. Operator actions are the
table of ``services.jobs.actions`` (the REST API's too). Not part of the MES contract:
excluded from the OpenAPI document.
"""

from __future__ import annotations

import datetime as dt
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Form, HTTPException, Query, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from jinja2 import Environment, FileSystemLoader
from sqlalchemy.orm import Session

from services.api.auth import TEST_CONTROLLER
from services.api.dashboard import queries
from services.api.dashboard.highlight import highlight
from services.api.dashboard.login_guard import key_id_of
from services.api.dashboard.scene import SceneCache, SceneError
from services.api.dashboard.session import (
    CSRF_FIELD,
    DashboardUser,
    LoginRefusedError,
    check_csrf,
    check_login_csrf,
    close_session,
    current_user,
    login_csrf,
    open_session,
    read_notice,
    read_user,
    safe_next,
    set_login_csrf_cookie,
    sign_notice,
)
from services.api.deps import ApiContext, get_context, get_session
from services.api.routes.jobs import served_media_type
from services.api.schemas import DecimalInt
from services.common import controllers
from services.common.models import Job
from services.common.repositories import artifacts as artifacts_repo
from services.common.repositories import events as events_repo
from services.common.storage import ArtifactNotFoundError
from services.jobs import actions, stages
from services.jobs import repository as jobs_repo
from services.jobs.repository import ERROR_KINDS, FilterError, JobFilter
from services.jobs.states import (
    ACTIVE,
    STATES,
    InvalidTransitionError,
    JobNotFoundError,
    JobServiceError,
    allowed_actions,
)

API_DIR = Path(__file__).resolve().parents[1]
# Autoescaping on: every job field (ids, errors, controller answers) is escaped in the HTML.
templates = Jinja2Templates(
    env=Environment(loader=FileSystemLoader(API_DIR / "templates"), autoescape=True)
)
_static = StaticFiles(directory=API_DIR / "static", check_dir=False)

router = APIRouter(include_in_schema=False)
User = Annotated[DashboardUser, Depends(current_user)]
Db = Annotated[Session, Depends(get_session)]
Ctx = Annotated[ApiContext, Depends(get_context)]

ACTION_LABELS = {name: action.label for name, action in actions.ACTIONS.items()}


@dataclass(frozen=True)
class DashboardConfig:
    """poll_interval_ms : how often a page with active jobs asks for fresh rows.
    idle_poll_interval_ms : how often the first page of the jobs list asks for new jobs while
        nothing on it is active (new jobs can arrive at any time; nothing else changes).
    counters_ttl_s : the header counters are computed at most this often per API process
        (every open list polls them; 0 computes them on every request)."""

    poll_interval_ms: int = 2000
    idle_poll_interval_ms: int = 5000
    counters_ttl_s: float = 5.0


def _config(request: Request) -> DashboardConfig:
    return getattr(request.app.state, "dashboard_config", None) or DashboardConfig()


_counters_lock = threading.Lock()


def _counters(request: Request, session: Session) -> queries.Counters:
    ttl = _config(request).counters_ttl_s
    state = request.app.state
    now = time.monotonic()
    with _counters_lock:
        cached: tuple[float, queries.Counters] | None = getattr(state, "dashboard_counters", None)
        if ttl > 0 and cached is not None and now - cached[0] < ttl:
            return cached[1]
    fresh = queries.counters(session)
    with _counters_lock:
        state.dashboard_counters = (now, fresh)
    return fresh


# --- formatting --------------------------------------------------------------------------


def _age(when: dt.datetime | None, now: dt.datetime) -> str:
    if when is None:
        return "—"
    s = max(0, int((now - when).total_seconds()))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min"
    if s < 86400:
        return f"{s // 3600} h {s % 3600 // 60:02d}"
    return f"{s // 86400} d"


def _utc(when: dt.datetime | None) -> str:
    return when.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M:%SZ") if when else "—"


def _mm(value: float | None, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _seconds(value: float | None) -> str:
    if value is None:
        return "—"
    if value < 60:
        return f"{value:.1f} s"
    return f"{int(value // 60)} min {int(value % 60):02d} s"


templates.env.filters.update(utc=_utc, mm=_mm, seconds=_seconds)
templates.env.globals.update(ACTIVE=ACTIVE, STATES=STATES, ERROR_KINDS=ERROR_KINDS, age=_age)


def _render(
    request: Request,
    name: str,
    context: dict[str, Any],
    *,
    status_code: int = 200,
    user: DashboardUser | None = None,
) -> HTMLResponse:
    nonce = secrets.token_urlsafe(16)
    base = {
        "user": user,
        "csrf": user.csrf if user else "",
        "csrf_field": CSRF_FIELD,
        "now": dt.datetime.now(dt.UTC),
        "nonce": nonce,
        "poll_ms": _config(request).poll_interval_ms,
    }
    response = templates.TemplateResponse(
        request, name, {**base, **context}, status_code=status_code
    )
    # Only our own scripts run (the import map carries the nonce); no framing, no plugins.
    response.headers["Content-Security-Policy"] = (
        f"default-src 'self'; script-src 'self' 'nonce-{nonce}'; style-src 'self'; "
        "img-src 'self' data:; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; "
        "form-action 'self'"
    )
    response.headers["Cache-Control"] = "no-store"
    response.headers["X-Content-Type-Options"] = "nosniff"
    return response


def _fragment(name: str, **context: Any) -> str:
    return templates.get_template(name).render(
        now=dt.datetime.now(dt.UTC), csrf_field=CSRF_FIELD, **context
    )


def _wants_json(request: Request) -> bool:
    return request.headers.get("accept", "").startswith("application/json")


# --- static files, login, logout ----------------------------------------------------------


@router.get("/static/{path:path}")
async def static_file(path: str, request: Request) -> Response:
    return await _static.get_response(path, request.scope)


@router.get("/")
def home() -> RedirectResponse:
    return RedirectResponse("/dashboard/jobs", status_code=303)


@router.get("/login")
def login_page(request: Request, session: Db, next: str | None = None) -> Response:
    if read_user(session, request) is not None:
        return RedirectResponse(safe_next(next), status_code=303)
    token, cookie = login_csrf(request)
    page = _render(request, "login.html", {"next": safe_next(next), "error": None, "token": token})
    if cookie is not None:
        set_login_csrf_cookie(request, page, cookie)
    return page


@router.post("/login")
def login(
    request: Request,
    session: Db,
    ctx: Ctx,
    api_key: Annotated[str, Form(max_length=200)] = "",
    csrf_token: Annotated[str, Form(max_length=200)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/dashboard/jobs",
) -> Response:
    check_login_csrf(request, csrf_token)
    presented = api_key.strip()
    address = request.client.host if request.client else "unknown"
    key_id = key_id_of(presented)
    page = {"next": safe_next(next), "token": csrf_token}
    wait_s = ctx.login_guard.retry_after_s(address, key_id)
    if wait_s is not None:
        error = f"too many refused sign-ins; try again in {wait_s} s"
        refused = _render(request, "login.html", {**page, "error": error}, status_code=429)
        refused.headers["Retry-After"] = str(wait_s)
        return refused
    response = RedirectResponse(safe_next(next), status_code=303)
    try:
        open_session(session, request, response, presented)
    except LoginRefusedError as exc:
        ctx.login_guard.failed(address, key_id)
        return _render(request, "login.html", {**page, "error": str(exc)}, status_code=403)
    ctx.login_guard.succeeded(key_id)
    return response


@router.post("/logout")
def logout(
    request: Request, user: User, session: Db, csrf_token: Annotated[str | None, Form()] = None
) -> Response:
    check_csrf(request, user, csrf_token)
    response = RedirectResponse("/login", status_code=303)
    close_session(session, user, response)
    return response


# --- jobs list ---------------------------------------------------------------------------


def _filter_of(values: Any) -> JobFilter:
    """The list's filter from its URL query or the bulk form. Raises FilterError."""

    def value(name: str) -> str | None:
        return str(values.get(name) or "") or None

    return JobFilter.of(
        [str(v) for v in values.getlist("state")],
        order_id=value("order_id"),
        case_id=value("case_id"),
        controller=value("controller"),
        created_from=value("created_from"),
        created_to=value("created_to"),
        text=value("q"),
        error_kind=value("error_kind"),
        from_name="from",
        to_name="to",
    )


def _filter_from_query(request: Request) -> JobFilter:
    return _filter_of(request.query_params)


def _page_size(value: int | None, ctx: ApiContext) -> int:
    size = value or ctx.settings.default_page_size
    return min(max(size, 1), max(queries.PAGE_SIZES))


@router.get("/dashboard/jobs")
def jobs_page(
    request: Request,
    user: User,
    session: Db,
    ctx: Ctx,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
    limit: Annotated[DecimalInt | None, Query(ge=1, le=500)] = None,
    notice: Annotated[str | None, Query(max_length=4000)] = None,
) -> Response:
    size = _page_size(limit, ctx)
    error = None
    # Before the query: a job created after this instant is new to an empty page.
    queried_at = dt.datetime.now(dt.UTC)
    try:
        flt = _filter_from_query(request)
        page = queries.list_jobs(session, flt, limit=size, cursor=cursor)
    except ValueError as exc:  # FilterError, or a foreign cursor
        error = str(exc)
        flt = JobFilter()
        page = queries.JobPage(rows=[], next_cursor=None, total=0, failed=0)
    query = flt.query_items()
    first_page = cursor is None and error is None
    context = {
        "flt": flt,
        "page": page,
        "error": error,
        "notice": read_notice(request, notice),
        "counters": _counters(request, session),
        "controllers": queries.controller_names(session),
        "filter_query": urlencode(query),
        "next_query": urlencode([*query, ("cursor", page.next_cursor), ("limit", size)])
        if page.next_cursor
        else None,
        "first_query": urlencode([*query, ("limit", size)]) if cursor else None,
        "reload_query": urlencode([*query, ("limit", size)]),
        # Only the newest-first page without a cursor takes in new jobs (at its top).
        "live_since": queries.top_position(page.rows, queried_at) if first_page else None,
        "idle_poll_ms": _config(request).idle_poll_interval_ms,
        "failed_count": page.failed,
        "limit": size,
    }
    return _render(request, "jobs.html", context, status_code=400 if error else 200, user=user)


def _row_json(row: queries.JobRow) -> dict[str, Any]:
    return {"id": row.id, "html": _fragment("_job_row.html", row=row), "active": row.active}


def _new_rows(request: Request, session: Session, since: str, added: int) -> dict[str, Any]:
    """The jobs above `since` within the filter of the request's query (the page's own)."""
    try:
        flt = _filter_from_query(request)
        new = queries.new_jobs(session, flt, since=since, room=queries.NEW_ROWS_LIMIT - added)
    except ValueError as exc:  # FilterError, or a foreign position
        raise HTTPException(400, str(exc)) from exc
    notice = None
    if new.too_many:
        notice = f"{new.count} new job{'s' if new.count != 1 else ''} — reload"
    total = jobs_repo.count(session, flt) if new.count else None
    return {
        "rows": [_row_json(r) for r in new.rows],
        "since": new.since,
        "count": new.count,
        "notice": notice,
        "total_html": _fragment("_total.html", total=total) if total is not None else None,
    }


@router.get("/dashboard/jobs/live")
def jobs_live(
    request: Request,
    user: User,
    session: Db,
    job_id: Annotated[
        list[str], Query(alias="id", max_length=max(queries.PAGE_SIZES) + queries.NEW_ROWS_LIMIT)
    ] = [],  # noqa: B006
    since: Annotated[str | None, Query(max_length=512)] = None,
    added: Annotated[DecimalInt, Query(ge=0)] = 0,
) -> JSONResponse:
    """Fresh rows (rendered by the list's row template) and counters for the polling list.
    With `since` (the first page's newest position, and the page's filter in the query) also
    the jobs submitted after it, newest first; `added` is how many the page took in already."""
    rows = queries.job_rows(session, job_id)
    body: dict[str, Any] = {
        "rows": {r.id: _row_json(r) for r in rows},
        "counters_html": _fragment("_counters.html", counters=_counters(request, session)),
    }
    if since is not None:
        body["new"] = _new_rows(request, session, since, added)
    return JSONResponse(body, headers={"Cache-Control": "no-store"})


@router.get("/dashboard/jobs/retry-failed")
def bulk_retry_confirm(request: Request, user: User, session: Db) -> Response:
    try:
        flt = _filter_from_query(request)
    except FilterError as exc:
        raise HTTPException(400, str(exc)) from exc
    count = jobs_repo.count(session, flt, state="failed")
    context = {
        "flt": flt,
        "count": count,
        "limit": queries.BULK_RETRY_LIMIT,
        "items": flt.query_items(),
        "filter_query": urlencode(flt.query_items()),
    }
    return _render(request, "bulk_retry.html", context, user=user)


@router.post("/dashboard/jobs/retry-failed")
async def bulk_retry(request: Request, user: User, session: Db, ctx: Ctx) -> Response:
    form = await request.form()
    check_csrf(request, user, str(form.get(CSRF_FIELD) or "") or None)

    try:
        flt = _filter_of(form)
    except FilterError as exc:
        raise HTTPException(400, str(exc)) from exc
    retried = 0
    for job_id in queries.failed_ids(session, flt):
        try:
            actions.perform(session, "retry", job_id, actor=user.actor, dispatch=ctx.dispatch)
            retried += 1
        except JobServiceError:
            # Retried or changed by someone else meanwhile: nothing to do for that one.
            session.rollback()
    notice = f"{retried} failed job{'s' if retried != 1 else ''} queued again"
    query = urlencode([*flt.query_items(), ("notice", sign_notice(request, notice))])
    return RedirectResponse(f"/dashboard/jobs?{query}", status_code=303)


# --- job detail --------------------------------------------------------------------------


def _job_or_404(session: Session, job_id: str) -> Job:
    job = jobs_repo.get(session, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return job


def _layer_plot(layers: list[Any]) -> dict[str, Any] | None:
    """Polylines of the z-layer scores (mean and max distance against dz), in SVG units."""
    rows = [x for x in layers if isinstance(x, dict) and {"dz_mm", "mean_mm", "max_mm"} <= x.keys()]
    if len(rows) < 2:
        return None
    rows.sort(key=lambda x: x["dz_mm"])
    width, height, pad = 560.0, 200.0, 32.0
    dz = [float(x["dz_mm"]) for x in rows]
    top = max(max(float(x["max_mm"]) for x in rows), 1e-9)
    lo, hi = dz[0], dz[-1] if dz[-1] > dz[0] else dz[0] + 1.0

    def xy(d: float, v: float) -> str:
        x = pad + (d - lo) / (hi - lo) * (width - 2 * pad)
        y = height - pad - v / top * (height - 2 * pad)
        return f"{x:.1f},{y:.1f}"

    best = min(rows, key=lambda x: float(x["mean_mm"]))
    return {
        "width": width,
        "height": height,
        "pad": pad,
        "mean": " ".join(xy(float(x["dz_mm"]), float(x["mean_mm"])) for x in rows),
        "max": " ".join(xy(float(x["dz_mm"]), float(x["max_mm"])) for x in rows),
        "best": xy(float(best["dz_mm"]), float(best["mean_mm"])).split(","),
        "best_dz": float(best["dz_mm"]),
        "lo": lo,
        "hi": hi,
        "top": top,
        "n": len(rows),
    }


def _modules(ctx: ApiContext, artifacts: list[Any]) -> list[dict[str, Any]]:
    out = []
    for a in artifacts:
        if not a.name.lower().endswith(".mod"):
            continue
        try:
            text = ctx.store.get(a.storage_key).decode("utf-8", errors="replace")
        except ArtifactNotFoundError:
            text = "! the module's bytes are missing from the artifact store"
        out.append({"name": a.name, "size": a.size, "lines": highlight(text)})
    return out


def _live_context(session: Session, job: Job) -> dict[str, Any]:
    return {
        "job": job,
        "events": events_repo.for_job(session, job.id),
        "uploads": queries.job_uploads(session, job.id),
        "actions": allowed_actions(job),
        "action_labels": ACTION_LABELS,
    }


@router.get("/dashboard/jobs/{job_id}")
def job_page(
    request: Request,
    job_id: str,
    user: User,
    session: Db,
    ctx: Ctx,
    notice: Annotated[str | None, Query(max_length=4000)] = None,
) -> Response:
    job = jobs_repo.get(session, job_id)
    context: dict[str, Any]
    if job is None:
        context = {"title": "No such job", "message": f"There is no job {job_id}."}
        return _render(request, "error.html", context, status_code=404, user=user)
    artifacts = artifacts_repo.for_job(session, job.id)
    reg = job.registration
    context = {
        **_live_context(session, job),
        "reg": reg,
        "toolpath": job.toolpath,
        "artifacts": artifacts,
        "pictures": [
            a for a in artifacts if a.media_type == "image/png" and a.name != "joints.png"
        ],
        "joints_picture": next((a for a in artifacts if a.name == "joints.png"), None),
        "robot": (job.toolpath.summary or {}).get("robot") if job.toolpath else None,
        "modules": _modules(ctx, artifacts),
        "plot": _layer_plot(reg.layers) if reg is not None else None,
        "notice": read_notice(request, notice),
        "queue_wait_s": (job.started_at - job.created_at).total_seconds()
        if job.started_at
        else None,
        "total_s": (job.finished_at - job.created_at).total_seconds() if job.finished_at else None,
    }
    return _render(request, "job.html", context, user=user)


@router.get("/dashboard/jobs/{job_id}/live")
def job_live(job_id: str, user: User, session: Db) -> JSONResponse:
    job = _job_or_404(session, job_id)
    live = _live_context(session, job)
    return JSONResponse(
        {
            "state": job.state,
            "active": job.state in ACTIVE,
            "progress_pct": job.progress_pct,
            "progress_stage": job.progress_stage,
            "updated_at": job.updated_at.isoformat(),
            "status_html": _fragment("_job_status.html", **live),
            "events_html": _fragment("_events.html", **live),
            "uploads_html": _fragment("_uploads.html", **live),
            "actions_html": _fragment("_actions.html", csrf=user.csrf, **live),
        },
        headers={"Cache-Control": "no-store"},
    )


def _scenes(request: Request) -> SceneCache:
    state = request.app.state
    if not hasattr(state, "dashboard_scenes"):
        state.dashboard_scenes = SceneCache()
    scenes: SceneCache = state.dashboard_scenes
    return scenes


@router.get("/dashboard/jobs/{job_id}/scene.json")
def job_scene(request: Request, job_id: str, user: User, session: Db, ctx: Ctx) -> Response:
    job = _job_or_404(session, job_id)
    artifacts = artifacts_repo.for_job(session, job.id)
    reg = job.registration
    reg_key = f"{reg.id}:{reg.created_at.isoformat()}" if reg is not None else ""

    def curve() -> list[Any] | None:  # read only when the scene is not cached
        if reg is None:
            return None
        try:
            points: list[Any] = stages.registration_result(session, ctx.store, job)[
                "registered_curve"
            ]
        except (LookupError, ValueError) as exc:
            raise SceneError(f"the registration result cannot be read: {exc}") from exc
        return points

    try:
        data = _scenes(request).get(ctx.store, job, artifacts, curve, reg_key)
    except SceneError as exc:
        raise HTTPException(404, str(exc)) from exc
    return Response(data, media_type="application/json", headers={"Cache-Control": "no-store"})


@router.get("/dashboard/jobs/{job_id}/artifacts/{name}")
def job_artifact(
    job_id: str, name: str, user: User, session: Db, ctx: Ctx, download: bool = False
) -> Response:
    job = _job_or_404(session, job_id)
    row = next((a for a in artifacts_repo.for_job(session, job.id) if a.name == name), None)
    if row is None:
        raise HTTPException(404, f"job {job_id} has no artifact {name!r}")
    try:
        data = ctx.store.get(row.storage_key)
    except ArtifactNotFoundError as exc:
        raise HTTPException(404, f"the bytes of {name!r} are missing from the store") from exc
    disposition = "attachment" if download or row.media_type != "image/png" else "inline"
    return Response(
        data,
        media_type=served_media_type(row),
        headers={
            "Content-Disposition": f'{disposition}; filename="{job.id}_{name}"',
            "ETag": f'"{row.sha256}"',
            "X-Content-Type-Options": "nosniff",
        },
    )


@router.post("/dashboard/jobs/{job_id}/actions/{action}")
def job_action(
    request: Request,
    job_id: str,
    action: str,
    user: User,
    session: Db,
    ctx: Ctx,
    csrf_token: Annotated[str | None, Form()] = None,
) -> Response:
    check_csrf(request, user, csrf_token)
    if action not in actions.ACTIONS:
        raise HTTPException(404, f"no action {action!r}")
    try:
        job = actions.perform(session, action, job_id, actor=user.actor, dispatch=ctx.dispatch)
    except JobNotFoundError as exc:
        raise HTTPException(404, str(exc)) from exc
    except InvalidTransitionError as exc:
        session.rollback()
        if _wants_json(request):
            return JSONResponse({"error": str(exc)}, status_code=409)
        query = urlencode({"notice": sign_notice(request, f"not done: {exc}")})
        return RedirectResponse(f"/dashboard/jobs/{job_id}?{query}", status_code=303)
    if _wants_json(request):
        return JSONResponse({"state": job.state, "job_id": job.id})
    done = f"{ACTION_LABELS[action]}: done, the job is now {job.state}"
    query = urlencode({"notice": sign_notice(request, done)})
    return RedirectResponse(f"/dashboard/jobs/{job.id}?{query}", status_code=303)


# --- controllers -------------------------------------------------------------------------


@router.get("/dashboard/controllers")
def controllers_page(
    request: Request,
    user: User,
    session: Db,
    notice: Annotated[str | None, Query(max_length=4000)] = None,
) -> Response:
    context = {
        "controllers": queries.controllers_overview(session),
        "notice": read_notice(request, notice),
        "may_test": TEST_CONTROLLER.allows(user.principal),
    }
    return _render(request, "controllers.html", context, user=user)


@router.post("/dashboard/controllers/{name}/test")
def controller_test(
    request: Request,
    name: str,
    user: User,
    session: Db,
    ctx: Ctx,
    csrf_token: Annotated[str | None, Form()] = None,
) -> Response:
    """Ask the gateway to connect, list the remote directory and read the controller state;
    the page shows the result once the gateway has stored it."""
    check_csrf(request, user, csrf_token)
    if not TEST_CONTROLLER.allows(user.principal):
        raise HTTPException(403, TEST_CONTROLLER.refusal(user.principal))
    try:
        controllers.request_check(session, name, dispatch=ctx.dispatch)
    except controllers.ControllerError as exc:
        raise HTTPException(404, str(exc)) from exc
    notice = f"{name}: connection test requested; the gateway's result appears below"
    query = urlencode({"notice": sign_notice(request, notice)})
    return RedirectResponse(f"/dashboard/controllers?{query}", status_code=303)
