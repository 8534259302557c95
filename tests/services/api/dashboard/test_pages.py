"""The jobs list (filters in the URL, pagination, counters), the job page, the operator actions
(CSRF, events with the actor) and the controllers page, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import html
import re
from pathlib import Path

import pytest
from markupsafe import escape
from sqlalchemy import select, update

from aligner_engine.pipeline import Artifact
from services.api.dashboard import queries
from services.common.models import Job, JobEvent
from services.jobs.messages import REGISTER_TASK, UPLOAD_QUEUE, UPLOAD_TASK
from tests.services.api.dashboard.conftest import Dash
from tests.support import jobs as seed
from tests.support.processes import free_port


def row_ids(page_html: str) -> list[str]:
    return re.findall(r'<tr id="job-(J[0-9A-F]+)"', page_html)


def set_created(dash: Dash, job_id: str, when: dt.datetime) -> None:
    with dash.sessions() as s:
        s.execute(update(Job).where(Job.id == job_id).values(created_at=when))
        s.commit()


def test_filters_combine_and_live_in_the_url(dash: Dash) -> None:
    dash.login()
    seed.add_controller(dash.sessions, "cell1")
    a = seed.submit(
        dash.sessions, dash.store, order_id="ORD-1", case_id="CASE-A", controller="cell1"
    )
    b = seed.submit(dash.sessions, dash.store, order_id="ORD-2", case_id="CASE-A")
    c = seed.submit(dash.sessions, dash.store, order_id="ORD-3", case_id="CASE-B")
    d = seed.submit(dash.sessions, dash.store, order_id="ORD-4", case_id="CASE-B")
    seed.fail(dash.sessions, b, "curve file has 2 points; needs at least 8")
    seed.needs_review(dash.sessions, dash.store, c)
    old = dt.datetime(2026, 1, 5, 12, 0, tzinfo=dt.UTC)
    set_created(dash, d, old)

    def shown(query: str) -> set[str]:
        response = dash.client.get(f"/dashboard/jobs?{query}")
        assert response.status_code == 200, response.text
        return set(row_ids(response.text))

    assert shown("") == {a, b, c, d}
    assert shown("state=failed&state=needs_review") == {b, c}
    assert shown("state=queued&case_id=CASE-B") == {d}
    assert shown("controller=cell1") == {a}
    assert shown("q=needs+at+least") == {b}  # free text finds the failure reason
    assert shown("q=ord-3") == {c}  # and ids, case-insensitively
    assert shown("q=100%25") == set()  # LIKE wildcards are literal
    assert shown("created_to=2026-02-01T00:00") == {d}
    assert shown("created_from=2026-02-01T00:00&order_id=ORD-1") == {a}
    # The page's own form and links carry the filter, so a reload or a shared link shows it.
    page = dash.client.get("/dashboard/jobs?state=failed&state=needs_review&q=ORD").text
    assert re.search(r'value="failed" checked', page) and re.search(
        r'value="needs_review" checked', page
    )
    assert 'name="q" value="ORD"' in page


def test_bad_filters_are_explained(dash: Dash) -> None:
    dash.login()
    for query, message in (
        ("state=sleeping", "unknown state 'sleeping'"),
        ("created_from=yesterday", "from: 'yesterday' is not a date and time"),
        ("created_from=2026-02-01T00:00&created_to=2026-01-01T00:00", "must be before"),
        ("cursor=garbage", "cursor is not one this service returned"),
    ):
        response = dash.client.get(f"/dashboard/jobs?{query}")
        assert response.status_code == 400
        assert str(escape(message)) in response.text, query


def test_rows_show_scores_cycle_upload_and_reason(dash: Dash) -> None:
    dash.login()
    seed.add_controller(dash.sessions, "cell1")
    ok = seed.submit(dash.sessions, dash.store, order_id="ORD-OK", controller="cell1")
    seed.register(dash.sessions, dash.store, ok, seed.outcome("ok", mean=0.0421, maximum=0.2134))
    seed.plan(dash.sessions, dash.store, ok)
    bad = seed.submit(dash.sessions, dash.store, order_id="ORD-BAD")
    seed.fail(dash.sessions, bad, "model has no triangles")
    page = dash.client.get("/dashboard/jobs").text
    row_ok = page[page.index(f'id="job-{ok}"') :].split("</tr>")[0]
    assert "0.042 / 0.213" in row_ok and "reg-ok" in row_ok
    assert "41.5 s" in row_ok  # cycle time
    assert "cell1" in row_ok and "queued" in row_ok  # upload queued to the controller
    row_bad = page[page.index(f'id="job-{bad}"') :].split("</tr>")[0]
    assert "input: model has no triangles" in row_bad


def test_pagination_walks_every_job_once(dash: Dash) -> None:
    dash.login()
    base = dt.datetime(2026, 3, 1, tzinfo=dt.UTC)
    made = []
    for i in range(23):
        job_id = seed.submit(dash.sessions, dash.store, order_id=f"P-{i}")
        # Equal timestamps in pairs: the id breaks ties, nothing is skipped or repeated.
        set_created(dash, job_id, base + dt.timedelta(minutes=i // 2))
        made.append(job_id)
    seen: list[str] = []
    url = "/dashboard/jobs?limit=5"
    pages = 0
    while url:
        page = dash.client.get(url).text
        assert "23 jobs" in page
        seen += row_ids(page)
        pages += 1
        match = re.search(r'href="(/dashboard/jobs\?[^"]*cursor=[^"]*)" id="older"', page)
        url = html.unescape(match.group(1)) if match else ""
    assert pages == 5
    assert len(seen) == 23 and set(seen) == set(made)


def test_counters(dash: Dash) -> None:
    dash.login()
    cid = seed.add_controller(dash.sessions, "cell1")
    for i, seconds in enumerate((2.0, 4.0, 9.0)):
        job_id = seed.submit(dash.sessions, dash.store, order_id=f"C-{i}")
        seed.register(dash.sessions, dash.store, job_id, seed.outcome(), elapsed_s=seconds)
    failed = seed.submit(dash.sessions, dash.store, order_id="C-F")
    seed.fail(dash.sessions, failed, "bad curve")
    yesterday = seed.submit(dash.sessions, dash.store, order_id="C-Y")
    set_created(dash, yesterday, dt.datetime.now(dt.UTC) - dt.timedelta(days=1, hours=1))
    seed.record_upload(dash.sessions, failed, cid, result="failed", error="503 busy")
    seed.record_upload(dash.sessions, failed, cid, result="ok")
    page = dash.client.get("/dashboard/jobs").text

    def counter(name: str) -> str:
        match = re.search(rf'data-counter="{name}">([^<]*)<', page)
        assert match, name
        return match.group(1)

    assert counter("planning") == "3"
    assert counter("failed") == "1"
    assert counter("queued") == "0"  # yesterday's queued job is not today's
    assert counter("median_registration") == "4.0 s"
    assert counter("failed_uploads") == "1"
    assert counter("finished_last_hour") == "0"


def test_job_fields_are_escaped(dash: Dash) -> None:
    dash.login()
    evil = '<script>alert("x")</script>'
    job_id = seed.submit(
        dash.sessions, dash.store, order_id="O<b>1", case_id='C"><img src=x onerror=alert(1)>',
        model=("<img src=x onerror=alert(2)>.ply", b"ply\n"),
    )  # fmt: skip
    seed.fail(dash.sessions, job_id, f"bad model {evil}")
    for path in ("/dashboard/jobs", f"/dashboard/jobs/{job_id}", "/dashboard/jobs?q=%3Cscript"):
        page = dash.client.get(path).text
        assert "<script>alert" not in page and "<img src=x" not in page and "O<b>1" not in page
        assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;" in page
    assert (
        "<code>&lt;img src=x onerror=alert(2)&gt;.ply</code>"
        in dash.client.get(f"/dashboard/jobs/{job_id}").text
    )
    # The RAPID module is shown highlighted, escaped too.
    other = seed.submit(dash.sessions, dash.store, order_id="O-2")
    seed.register(dash.sessions, dash.store, other, seed.outcome())
    seed.plan(dash.sessions, dash.store, other, module_text=f"MODULE T1\n  ! {evil}\nENDMODULE\n")
    page = dash.client.get(f"/dashboard/jobs/{other}").text
    assert '<span class="r-cm">! &lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;</span>' in page


def test_a_submitted_file_is_offered_as_an_opaque_download(dash: Dash) -> None:
    dash.login()
    formula = b'=HYPERLINK("http://attacker.invalid/x","open"),+1,-2\n'
    job_id = seed.submit(dash.sessions, dash.store, curve=("curve.csv", formula))
    got = dash.client.get(f"/dashboard/jobs/{job_id}/artifacts/input_curve.csv")
    assert got.status_code == 200 and got.content == formula
    assert got.headers["content-type"] == "application/octet-stream"
    assert got.headers["content-disposition"].startswith("attachment;")
    assert got.headers["x-content-type-options"] == "nosniff"


def test_job_page_shows_review_reasons_timings_plot_module(dash: Dash) -> None:
    dash.login()
    job_id = seed.submit(dash.sessions, dash.store, order_id="R-1")
    seed.needs_review(dash.sessions, dash.store, job_id, module_name="J_R1")
    page = dash.client.get(f"/dashboard/jobs/{job_id}").text
    assert 'data-state="needs_review"' in page
    assert "max distance 1.40 mm is above the 1.00 mm limit" in page
    assert "0.310 / 1.120 / 1.400 mm" in page  # mean / p95 / max
    assert "curve_noise_mm" in page  # trust figures
    assert "registration · search" in page and "3.5 s" in page  # timings
    assert 'id="layer-plot"' in page and "best layer dz = 1.00 mm over 8 layers" in page
    assert '<span class="r-kw">MODULE</span> J_R1' in page
    assert '<span class="r-fn">MoveL</span>' in page and '<span class="r-op">\\WObj</span>' in page
    assert "/artifacts/J_R1.mod?download=1" in page
    assert 'id="action-approve"' in page and 'id="action-cancel"' in page
    assert 'id="action-retry"' not in page
    download = dash.client.get(f"/dashboard/jobs/{job_id}/artifacts/J_R1.mod?download=1")
    assert download.status_code == 200
    assert download.headers["content-disposition"] == f'attachment; filename="{job_id}_J_R1.mod"'
    assert download.text.startswith("MODULE J_R1")
    # Events timeline, kept across a retry.
    assert "registration needs an operator&#39;s review" in page
    assert dash.client.get(f"/dashboard/jobs/{job_id}/artifacts/nope.mod").status_code == 404
    missing = dash.client.get("/dashboard/jobs/J<b>NOPE")
    assert missing.status_code == 404 and "There is no job J&lt;b&gt;NOPE." in missing.text


def test_approve_sends_to_the_gateway_and_records_the_operator(dash: Dash) -> None:
    seed.add_controller(dash.sessions, "cell1")
    csrf = dash.login(dash.key("operator", "ann"))
    job_id = seed.submit(dash.sessions, dash.store, order_id="A-1", controller="cell1")
    seed.needs_review(dash.sessions, dash.store, job_id)
    url = f"/dashboard/jobs/{job_id}/actions/approve"
    # Without the session's CSRF token nothing happens.
    assert dash.client.post(url, follow_redirects=False).status_code == 403
    assert dash.client.post(url, data={"csrf_token": "x" * 32}).status_code == 403
    with dash.sessions() as s:
        assert s.get(Job, job_id).state == "needs_review"  # type: ignore[union-attr]
    response = dash.client.post(url, headers={"Accept": "application/json", "X-CSRF-Token": csrf})
    assert response.status_code == 200 and response.json()["state"] == "ready"
    assert (UPLOAD_TASK, job_id, UPLOAD_QUEUE) in dash.sent
    # Waiting for the gateway counts as live: the page keeps polling until the upload ends.
    assert dash.client.get(f"/dashboard/jobs/{job_id}/live").json()["active"] is True
    with dash.sessions() as s:
        last = s.scalars(
            select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id.desc())
        ).first()
        assert last is not None
        assert (last.to_state, last.actor) == ("ready", "operator:ann")
        assert s.get(Job, job_id).approved_by == "operator:ann"  # type: ignore[union-attr]
    # A second approve is refused by the state machine, not applied twice.
    again = dash.client.post(url, headers={"Accept": "application/json", "X-CSRF-Token": csrf})
    assert again.status_code == 409 and "cannot go from ready to ready" in again.json()["error"]


def test_retry_cancel_and_reupload_by_form(dash: Dash) -> None:
    seed.add_controller(dash.sessions, "cell1")
    csrf = dash.login()
    failed = seed.submit(dash.sessions, dash.store, order_id="F-1")
    seed.fail(dash.sessions, failed, "bad curve")
    response = dash.client.post(
        f"/dashboard/jobs/{failed}/actions/retry", data={"csrf_token": csrf}, follow_redirects=False
    )
    assert response.status_code == 303
    shown = dash.client.get(response.headers["location"]).text
    assert '<p class="notice" role="status">Retry: done, the job is now queued</p>' in shown
    assert (REGISTER_TASK, failed, "compute") in dash.sent
    page = dash.client.get(f"/dashboard/jobs/{failed}").text
    assert "bad curve" in page and "retry requested" in page  # history kept across the retry

    cancel = dash.client.post(f"/dashboard/jobs/{failed}/actions/cancel", data={"csrf_token": csrf})
    assert "the job is now cancelled" in cancel.text
    with dash.sessions() as s:
        event = s.scalars(
            select(JobEvent).where(JobEvent.job_id == failed).order_by(JobEvent.id.desc())
        ).first()
        assert event is not None and event.reason == "cancelled by operator"

    done = seed.submit(dash.sessions, dash.store, order_id="D-1", controller="cell1")
    seed.register(dash.sessions, dash.store, done, seed.outcome())
    seed.plan(dash.sessions, dash.store, done)
    with dash.sessions() as s:
        s.execute(update(Job).where(Job.id == done).values(state="done", upload_state="done"))
        s.commit()
    assert 'id="action-reupload"' in dash.client.get(f"/dashboard/jobs/{done}").text
    dash.sent.clear()
    dash.client.post(f"/dashboard/jobs/{done}/actions/reupload", data={"csrf_token": csrf})
    assert dash.sent == [(UPLOAD_TASK, done, UPLOAD_QUEUE)]
    refused = dash.client.post(f"/dashboard/jobs/{done}/actions/launch", data={"csrf_token": csrf})
    assert refused.status_code == 404


def test_bulk_retry_shows_the_count_first(dash: Dash) -> None:
    csrf = dash.login()
    failed = []
    for i in range(3):
        job_id = seed.submit(dash.sessions, dash.store, order_id=f"B-{i}", case_id="CASE-X")
        seed.fail(dash.sessions, job_id, "engine input error")
        failed.append(job_id)
    other = seed.submit(dash.sessions, dash.store, order_id="B-9", case_id="CASE-Y")
    seed.fail(dash.sessions, other, "engine input error")
    seed.submit(dash.sessions, dash.store, order_id="B-Q", case_id="CASE-X")  # queued
    page = dash.client.get("/dashboard/jobs?case_id=CASE-X").text
    assert "Retry the 3 failed jobs in this filter" in page
    confirm = dash.client.get("/dashboard/jobs/retry-failed?case_id=CASE-X")
    assert "<strong>3</strong> failed jobs match this filter" in confirm.text
    assert dash.sent == []  # showing the count changes nothing
    assert (
        dash.client.post("/dashboard/jobs/retry-failed", data={"case_id": "CASE-X"}).status_code
        == 403
    )
    done = dash.client.post(
        "/dashboard/jobs/retry-failed", data={"case_id": "CASE-X", "csrf_token": csrf}
    )
    assert "3 failed jobs queued again" in done.text
    assert sorted(j for _, j, _ in dash.sent) == sorted(failed)
    with dash.sessions() as s:
        assert s.get(Job, other).state == "failed"  # type: ignore[union-attr]
        actors = set(s.scalars(select(JobEvent.actor).where(JobEvent.reason == "retry requested")))
        assert actors == {"operator:ann"}


def test_live_endpoints_render_rows_and_job_fragments(dash: Dash) -> None:
    dash.login()
    job_id = seed.submit(dash.sessions, dash.store, order_id="L-1")
    live = dash.client.get(f"/dashboard/jobs/live?id={job_id}&id=JMISSING").json()
    assert set(live["rows"]) == {job_id}
    assert live["rows"][job_id]["active"] is True
    assert f'<tr id="job-{job_id}"' in live["rows"][job_id]["html"]
    assert 'data-counter="queued">1<' in live["counters_html"]
    seed.fail(dash.sessions, job_id, "gone wrong")
    detail = dash.client.get(f"/dashboard/jobs/{job_id}/live").json()
    assert detail["state"] == "failed" and detail["active"] is False
    assert "gone wrong" in detail["events_html"] and 'id="action-retry"' in detail["actions_html"]


def live_since(page_html: str) -> str:
    match = re.search(r'<table class="jobs" id="jobs" data-since="([^"]+)"', page_html)
    assert match, "the page takes in no new jobs"
    return html.unescape(match.group(1))


def test_first_page_takes_in_new_jobs_of_its_filter(dash: Dash) -> None:
    dash.login()
    known = seed.submit(dash.sessions, dash.store, order_id="N-1", case_id="CASE-N")
    seed.submit(dash.sessions, dash.store, order_id="N-OLD", case_id="CASE-X")
    page = dash.client.get("/dashboard/jobs?case_id=CASE-N&state=queued&state=failed").text
    assert row_ids(page) == [known]
    since = live_since(page)
    # Only the first page takes in new jobs: an older page (a cursor) and a bad filter do not.
    older = dash.client.get("/dashboard/jobs?case_id=CASE-N&limit=1&cursor=" + since).text
    assert 'data-since="' not in older
    assert 'data-since="' not in dash.client.get("/dashboard/jobs?state=sleeping").text

    new = seed.submit(dash.sessions, dash.store, order_id="N-2", case_id="CASE-N")
    newer = seed.submit(dash.sessions, dash.store, order_id="N-3", case_id="CASE-N")
    seed.submit(dash.sessions, dash.store, order_id="N-4", case_id="CASE-Y")  # other case
    done = seed.submit(dash.sessions, dash.store, order_id="N-5", case_id="CASE-N")
    seed.register(dash.sessions, dash.store, done, seed.outcome())  # planning: other state

    def poll(since: str, added: int = 0) -> dict[str, object]:
        query = [("case_id", "CASE-N"), ("state", "queued"), ("state", "failed")]
        query += [("since", since), ("added", str(added)), ("id", known)]
        response = dash.client.get("/dashboard/jobs/live", params=query)
        assert response.status_code == 200, response.text
        body = response.json()
        assert set(body["rows"]) == {known}  # the rows on the page are refreshed as before
        return dict(body["new"])

    fresh = poll(since)
    rows = fresh["rows"]
    assert isinstance(rows, list)
    # Newest first, the list's own row template, nothing already on the page or outside it.
    assert [r["id"] for r in rows] == [newer, new]
    assert f'<tr id="job-{newer}"' in rows[0]["html"] and rows[0]["active"] is True
    assert fresh["notice"] is None and fresh["count"] == 2
    assert "3 jobs" in str(fresh["total_html"])
    # The next poll asks from the newest row it took in: nothing is new twice.
    again = poll(str(fresh["since"]), added=2)
    assert again["rows"] == [] and again["count"] == 0 and again["total_html"] is None
    assert again["since"] == fresh["since"]

    # More new jobs than the page has room for: their count and a reload link, no rows.
    full = poll(since, added=queries.NEW_ROWS_LIMIT - 1)
    assert full["rows"] == [] and full["count"] == 2
    assert full["notice"] == "2 new jobs — reload" and full["since"] == since
    assert dash.client.get("/dashboard/jobs/live?since=garbage").status_code == 400
    bad = dash.client.get("/dashboard/jobs/live", params={"state": "sleeping", "since": since})
    assert bad.status_code == 400


def test_new_jobs_past_the_limit_are_counted_not_sent(dash: Dash) -> None:
    dash.login()
    page = dash.client.get("/dashboard/jobs?q=CAP-").text
    assert row_ids(page) == []
    since = live_since(page)  # an empty page: every job created after it loaded is new
    for i in range(queries.NEW_ROWS_LIMIT + 1):
        seed.submit(dash.sessions, dash.store, order_id=f"CAP-{i}")
    seed.submit(dash.sessions, dash.store, order_id="OTHER")
    response = dash.client.get("/dashboard/jobs/live", params={"q": "CAP-", "since": since})
    fresh = response.json()["new"]
    assert fresh["rows"] == [] and fresh["count"] == queries.NEW_ROWS_LIMIT + 1
    assert fresh["notice"] == f"{queries.NEW_ROWS_LIMIT + 1} new jobs — reload"
    # Without `since` (any page but the first) the live poll sends no new jobs.
    assert "new" not in dash.client.get("/dashboard/jobs/live?q=CAP-").json()


def test_controllers_page(dash: Dash) -> None:
    dash.login()
    cid = seed.add_controller(dash.sessions, "irc5-cell2", protocol="rws1")
    job_id = seed.submit(dash.sessions, dash.store, order_id="U-1", controller="irc5-cell2")
    seed.record_upload(
        dash.sessions,
        job_id,
        cid,
        result="failed",
        error="controller rejected (-1073445871): module has errors",
    )
    page = dash.client.get("/dashboard/controllers").text
    assert "irc5-cell2" in page and "rws1" in page and "127.0.0.1:2121/hd0a/jobs" in page
    assert "module has errors" in page


@pytest.mark.parametrize("path", ["/static/app.css", "/static/dashboard.js", "/static/viewer.js"])
def test_static_files_are_served_locally(dash: Dash, path: str) -> None:
    response = dash.client.get(path)
    assert response.status_code == 200 and response.headers.get("etag")


def test_bulk_retry_respects_a_state_filter_without_failed(dash: Dash) -> None:
    csrf = dash.login()
    job_id = seed.submit(dash.sessions, dash.store, order_id="BS-1")
    seed.fail(dash.sessions, job_id, "engine input error")
    assert "Retry the" not in dash.client.get("/dashboard/jobs?state=queued").text
    assert (
        "No failed job matches" in dash.client.get("/dashboard/jobs/retry-failed?state=queued").text
    )
    done = dash.client.post(
        "/dashboard/jobs/retry-failed", data={"state": "queued", "csrf_token": csrf}
    )
    assert "0 failed jobs queued again" in done.text and dash.sent == []


def test_test_connection_against_the_mocked_ftp_controller(
    dash: Dash, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mock_controller.ftp_server import MockFtpServer
    from mock_controller.state import MockController
    from services.common.models import Controller
    from services.jobs.messages import CHECK_CONTROLLER_TASK
    from services.robot_gateway.settings import GatewaySettings
    from services.robot_gateway.tasks import GatewayContext, run_check

    csrf = dash.login(dash.key("admin", "root"))
    mock = MockController(tmp_path / "controller", username="robot", password="s3cret")
    (mock.home / "trim").mkdir()
    (mock.home / "trim" / "OLD.mod").write_text("MODULE OLD\nENDMODULE\n")
    server = MockFtpServer(mock)
    server.start()
    monkeypatch.setenv("ALIGNER_ROBOT_DASH_FTP_USER", "robot")
    monkeypatch.setenv("ALIGNER_ROBOT_DASH_FTP_PASS", "s3cret")
    try:
        with dash.sessions() as s:
            for name, port in (("mock-ftp", server.port), ("dead-ftp", free_port())):
                s.add(Controller(name=name, host="127.0.0.1", port=port, protocol="ftp",
                                 remote_dir="/trim", username_env="ALIGNER_ROBOT_DASH_FTP_USER",
                                 password_env="ALIGNER_ROBOT_DASH_FTP_PASS",
                                 connect_timeout_s=2.0))  # fmt: skip
            s.commit()
        assert dash.client.post("/dashboard/controllers/mock-ftp/test").status_code == 403
        for name in ("mock-ftp", "dead-ftp"):
            asked = dash.client.post(
                f"/dashboard/controllers/{name}/test", data={"csrf_token": csrf}
            )
            assert f"{name}: connection test requested" in asked.text
            assert "requested, waiting for the gateway" in asked.text
        # The dashboard only asked; the gateway runs the test and stores what it found.
        assert dash.sent == [
            (CHECK_CONTROLLER_TASK, "mock-ftp", UPLOAD_QUEUE),
            (CHECK_CONTROLLER_TASK, "dead-ftp", UPLOAD_QUEUE),
        ]
        gateway = GatewayContext(
            GatewaySettings(database_url=dash.db_url, data_dir=tmp_path / "gw")
        )
        assert [run_check(gateway, name) for _, name, _ in dash.sent] == ["ok", "failed"]
        page = dash.client.get("/dashboard/controllers").text
        assert "connected" in page and "1 entries in the remote directory" in page
        assert "not reachable (unreachable)" in page
        assert "s3cret" not in page
        with dash.sessions() as s:
            row = s.scalars(select(Controller).where(Controller.name == "mock-ftp")).one()
            assert row.last_contact_at is not None
        missing = dash.client.post("/dashboard/controllers/nope/test", data={"csrf_token": csrf})
        assert missing.status_code == 404
    finally:
        server.stop()


def test_operators_get_no_connection_test_the_api_forbids_them(dash: Dash) -> None:
    from services.common.models import Controller

    with dash.sessions() as s:
        s.add(Controller(name="cell-9", host="127.0.0.1", port=21, protocol="ftp",
                         remote_dir="/trim", username_env="ALIGNER_ROBOT_U"))  # fmt: skip
        s.commit()
    csrf = dash.login()  # an operator
    page = dash.client.get("/dashboard/controllers").text
    assert "cell-9" in page and 'id="test-cell-9"' not in page and "admin only" in page
    refused = dash.client.post("/dashboard/controllers/cell-9/test", data={"csrf_token": csrf})
    assert refused.status_code == 403
    assert "may not ask for a controller connection test (needs admin)" in refused.text
    assert dash.sent == []
    with dash.sessions() as s:
        assert s.scalars(select(Controller.check_state)).one() is None


def test_counters_are_shared_for_their_ttl_but_rows_never_are(dash: Dash) -> None:
    from services.api.dashboard.routes import DashboardConfig

    dash.app.state.dashboard_config = DashboardConfig(counters_ttl_s=60)
    dash.login()
    assert 'data-counter="queued">0<' in dash.client.get("/dashboard/jobs").text
    job_id = seed.submit(dash.sessions, dash.store, order_id="TTL-1")
    page = dash.client.get("/dashboard/jobs").text
    assert 'data-counter="queued">0<' in page  # computed at most once a minute here
    assert f'id="job-{job_id}"' in page


def test_a_crafted_notice_is_not_shown(dash: Dash) -> None:
    dash.login()
    page = dash.client.get("/dashboard/jobs?notice=Your+key+expired,+paste+it+at+evil.example")
    assert page.status_code == 200 and "evil.example" not in page.text


def test_job_page_shows_the_cut_against_the_design(dash: Dash) -> None:
    dash.login()
    job_id = seed.submit(dash.sessions, dash.store, order_id="D-1")
    seed.register(dash.sessions, dash.store, job_id, seed.outcome())
    review = [
        {"reason": "bridged_gap", "message": "missing stretch(es) bridged on the surface: 22.4 mm"}
    ]
    summary = {
        "cycle_time_s": 16.0, "n_targets": 640, "status": "needs_review",
        "deviation_max_mm": 0.1234, "deviation_p95_mm": 0.0456, "deviation_tolerance_mm": 0.3,
        "n_off_surface_dropped": 4, "n_stray_dropped": 2, "bridged_length_mm": 22.4,
        "bridged_share": 0.07, "review": review,
    }  # fmt: skip
    seed.plan(
        dash.sessions, dash.store, job_id, summary=summary, status="needs_review",
        reasons=("bridged_gap",),
    )  # fmt: skip
    page = dash.client.get(f"/dashboard/jobs/{job_id}").text
    assert 'id="design-fit"' in page
    assert "0.123 / 0.046 mm (tolerance 0.3 mm)" in page
    assert "4 off the model, 2 stray" in page and "22.4 mm (7 % of the loop)" in page
    assert "<b>bridged_gap</b>: missing stretch(es) bridged on the surface: 22.4 mm" in page
    assert 'id="deviation-legend"' in page


ROBOT = {
    "model": "IRB1600-6/1.2",
    "mounting": "workpiece_on_robot",
    "base_frame": {"xyz_mm": [0.0, 0.0, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]},
    "feasible": True,
    "within_margins": False,
    "configuration": 0,
    "min_abs_j5_deg": 61.7,
    "singularity_margin_deg": 10.0,
    "j4_travel_deg": 137.2,
    "j6_travel_deg": 141.7,
    "min_margin_deg": {"J1": 170.4, "J2": 70.4, "J3": 27.6, "J4": 42.9, "J5": 3.5, "J6": 223.2},
    "cycle_time_feed_s": 15.3,
    "cycle_time_joint_limited_s": 15.4,
    "joint_paced_moves": 2,
    "joint_paced_by": {"J4": 2},
    "reasons": ["target 414: J5 -111.3° within 5° of -115°"],
}
PNG = b"\x89PNG\r\n\x1a\n" + b"0" * 16


def test_robot_figures_joints_picture_and_infeasible_filter(dash: Dash) -> None:
    dash.login()
    planned = seed.submit(dash.sessions, dash.store, order_id="R-1")
    seed.register(dash.sessions, dash.store, planned, seed.outcome())
    seed.plan(
        dash.sessions,
        dash.store,
        planned,
        summary={"cycle_time_s": 15.3, "n_targets": 180, "robot": ROBOT},
        extra=[Artifact("joints.png", "image/png", PNG)],
    )
    unreachable = seed.submit(dash.sessions, dash.store, order_id="R-2")
    line = "target 212: J4 203.1° beyond +200° for every tool rotation"
    seed.fail_plan(dash.sessions, dash.store, unreachable, line)
    other = seed.submit(dash.sessions, dash.store, order_id="R-3")
    seed.fail(dash.sessions, other, "model has no triangles")

    page = dash.client.get(f"/dashboard/jobs/{planned}").text
    figures = page[page.index('id="robot-figures"') :]
    assert "IRB1600-6/1.2" in figures and "61.7°" in figures and "137° / 142°" in figures
    assert "J5 3.5°" in figures and "only inside the margins: review" in figures
    assert "target 414: J5 -111.3° within 5° of -115°" in figures
    assert f'src="/dashboard/jobs/{planned}/artifacts/joints.png"' in page
    picture = dash.client.get(f"/dashboard/jobs/{planned}/artifacts/joints.png")
    assert picture.status_code == 200 and picture.content == PNG

    failed_page = dash.client.get(f"/dashboard/jobs/{unreachable}").text
    assert f"The arm cannot run this path: {line}" in failed_page

    listed = dash.client.get("/dashboard/jobs?error_kind=robot_reach")
    assert listed.status_code == 200
    assert set(row_ids(listed.text)) == {unreachable}
    assert 'value="robot_reach" selected' in listed.text
    assert dash.client.get("/dashboard/jobs?error_kind=nonsense").status_code in (200, 400)
    assert "unknown failure kind" in dash.client.get("/dashboard/jobs?error_kind=nonsense").text
