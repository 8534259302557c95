"""The dashboard in a real browser against the running service with real jobs: sign in, filter,
open a job and see the 3D view render, approve a needs_review job and retry a failed one
(state changes without reload), sign out; unauthenticated requests go to the login page; jobs
submitted after the list loaded appear on it when they match its filter; the API docs page
renders with no other origin reachable (a shop-floor network has no internet)."""

from __future__ import annotations

import re
from typing import Any

from services.api.dashboard.session import LOGIN_REFUSED
from tests.browser.conftest import CONTROLLER, LiveService, save_screenshot

# Pixels of the 3D canvas that differ from its clear colour (0x1d2330), pixels of the trim
# line, coloured by its deviation from the cut (green, yellow, red: little blue, unlike the
# beige model and the blue tool axes), and those in the colours within the tolerance.
CANVAS_PIXELS_JS = """() => {
  const src = document.querySelector('#viewer canvas');
  const c = document.createElement('canvas');
  c.width = src.width; c.height = src.height;
  const g = c.getContext('2d');
  g.drawImage(src, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let drawn = 0, line = 0, within = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (Math.abs(d[i] - 0x1d) + Math.abs(d[i + 1] - 0x23) + Math.abs(d[i + 2] - 0x30) > 40) drawn++;
    if (d[i + 2] < 80 && (d[i + 1] > 150 || d[i] > 200)) line++;
    if (d[i + 2] < 80 && d[i + 1] > 150) within++;
  }
  return {drawn, line, within, total: d.length / 4};
}"""


def sign_in(page: Any, live: LiveService, target: str = "/dashboard/jobs") -> None:
    page.goto(live.url + target)
    assert "/login" in page.url
    page.fill("#api_key", live.operator_key)
    page.click("#sign-in")
    page.wait_for_url(re.compile(re.escape(live.url + target)))


def test_the_api_docs_render_with_no_other_origin_reachable(
    browser_page: Any, live_service: LiveService
) -> None:
    page = browser_page
    foreign: list[str] = []

    def same_origin_only(route: Any) -> None:
        if route.request.url.startswith(live_service.url + "/"):
            route.continue_()
        else:
            foreign.append(route.request.url)
            route.abort()

    page.route("**/*", same_origin_only)
    page.goto(live_service.url + "/docs")
    page.wait_for_selector(".swagger-ui .info .title")
    assert "Aligner CAM job service" in page.locator(".swagger-ui .info .title").inner_text()
    page.wait_for_selector(".swagger-ui .opblock")
    assert page.locator(".swagger-ui .opblock").count() > 10
    assert foreign == []


def test_unauthenticated_request_goes_to_login(
    browser_page: Any, live_service: LiveService
) -> None:
    page = browser_page
    page.goto(live_service.url + "/dashboard/controllers")
    assert page.url == live_service.url + "/login?next=/dashboard/controllers"
    assert page.locator("#api_key").is_visible()
    # A wrong key is refused on the page itself.
    page.fill("#api_key", "alk_000000000000_" + "x" * 43)
    page.click("#sign-in")
    assert LOGIN_REFUSED in page.locator(".error").inner_text()


def test_operator_filters_opens_approves_retries_and_signs_out(
    browser_page: Any, live_service: LiveService
) -> None:
    page = browser_page
    live = live_service
    ok, review, failed = live.jobs["ok"], live.jobs["review"], live.jobs["failed"]
    assert live.job(ok)["state"] == "done"
    assert live.job(review)["state"] == "needs_review"
    assert live.job(failed)["state"] == "failed"
    sign_in(page, live)

    # The list: every job, its state and the failure reason in the row.
    for job_id in (ok, review, failed):
        assert page.locator(f"#job-{job_id}").is_visible()
    assert "registration" in page.locator(f"#job-{failed} .reason").inner_text()
    save_screenshot(page, "dashboard_list.png")

    # Filter by two states with the form: the URL carries the filter.
    page.check("input[name=state][value=needs_review]")
    page.check("input[name=state][value=failed]")
    page.click("#apply-filters")
    page.wait_for_url(re.compile(r"state=needs_review&state=failed"))
    rows = page.locator("#jobs tr[data-job-id]")
    assert sorted(rows.evaluate_all("rs => rs.map(r => r.dataset.jobId)")) == sorted(
        [review, failed]
    )
    page.reload()
    assert page.locator("#jobs tr[data-job-id]").count() == 2

    # The finished job: the 3D view renders the model and the trim line coloured by deviation.
    page.goto(f"{live.url}/dashboard/jobs/{ok}")
    page.wait_for_selector("#viewer[data-state=rendered]")
    pixels = page.evaluate(CANVAS_PIXELS_JS)
    assert pixels["drawn"] > 0.05 * pixels["total"], pixels
    assert pixels["line"] > 50, pixels
    # an ok job: the line in the colours within the tolerance (green to yellow), none red
    assert pixels["within"] > 0.8 * pixels["line"], pixels
    assert page.locator("#deviation-legend").is_visible()
    assert page.locator(".rapid-code .r-kw").first.inner_text() == "MODULE"
    save_screenshot(page, "dashboard_job.png", full_page=False)  # status, 3D view, scores
    save_screenshot(page, "dashboard_job_full.png")

    # Approve the needs_review job: confirmed, then its state changes on this page (no reload)
    # while the gateway uploads its module to the mocked controller.
    page.goto(f"{live.url}/dashboard/jobs/{review}")
    assert "distance_over_limit" in page.locator("#reasons").inner_text()
    page.evaluate("window.__notReloaded = true")
    page.click("#action-approve")
    page.wait_for_selector("#job-state:not([data-state=needs_review])")
    page.wait_for_selector("#job-state[data-state=done]", timeout=60_000)
    assert page.evaluate("window.__notReloaded") is True
    events = page.locator("#job-events").inner_text()
    assert "approved by operator" in events and "operator:ann" in events
    assert f"module uploaded to {CONTROLLER}" in events
    assert page.locator("#job-uploads tr.upload-ok").count() == 1
    assert live.job(review)["state"] == "done"
    assert len(list(live.controller_home.rglob("*.mod"))) == 1  # on the controller's disk

    # Retry the failed job: queued again, and the worker runs it again (live, no reload).
    page.goto(f"{live.url}/dashboard/jobs/{failed}")
    page.evaluate("window.__notReloaded = true")
    page.click("#action-retry")
    page.wait_for_function(
        "() => document.querySelector('#job-events').innerText.includes('retry requested')"
    )
    page.wait_for_function(
        "() => document.querySelectorAll('#job-events li').length > 4 && "
        "document.querySelector('#job-state').dataset.state === 'failed'",
        timeout=120_000,
    )
    assert page.evaluate("window.__notReloaded") is True
    events = page.locator("#job-events li").all_inner_texts()
    assert sum("queued → registering" in e for e in events) == 2  # both runs kept

    # Sign out: the session is gone.
    page.click("#logout")
    page.wait_for_url(re.compile(r"/login$"))
    page.goto(live.url + "/dashboard/jobs")
    assert "/login" in page.url


def row_ids(page: Any) -> list[str]:
    return list(
        page.locator("#jobs tr[data-job-id]").evaluate_all("rs => rs.map(r => r.dataset.jobId)")
    )


def test_new_jobs_of_the_filter_appear_on_the_first_page_without_reload(
    browser_page: Any, live_service: LiveService
) -> None:
    # Last in this module: its jobs would otherwise show in the other test's lists.
    page = browser_page
    live = live_service
    sign_in(page, live, "/dashboard/jobs?q=LIVE-")
    assert page.locator("#jobs td.empty").is_visible()  # nothing matches yet, nothing is active
    page.evaluate("window.__notReloaded = true")
    # The job outside the filter first: once the matching one shows, a poll ran after both.
    other = live.submit("OTHER-1")
    first = live.submit("LIVE-1")
    page.wait_for_selector(f"#job-{first}.new-row", timeout=30_000)  # highlighted
    assert page.locator(f"#job-{other}").count() == 0
    assert page.locator("#jobs td.empty").count() == 0
    assert page.locator("#total").inner_text() == "1 job"
    # The next one goes on top: the page now asks from its newest row.
    second = live.submit("LIVE-2")
    page.wait_for_selector(f"#job-{second}.new-row", timeout=30_000)
    assert row_ids(page) == [second, first]
    save_screenshot(page, "dashboard_list_new_jobs.png")
    # Rows taken in live are refreshed like the others while the worker runs them, and the
    # highlight goes.
    for job_id in (first, second):
        page.wait_for_selector(f"#job-{job_id}[data-state=done]:not(.new-row)", timeout=120_000)
    # Nothing on the page is active now, yet it keeps asking for new jobs (more slowly).
    assert page.locator("#jobs tr[data-active='1']").count() == 0
    assert page.locator("#live-indicator").is_visible()
    third = live.submit("LIVE-3")
    page.wait_for_selector(f"#job-{third}.new-row", timeout=30_000)
    assert row_ids(page) == [third, second, first]
    assert page.locator(f"#job-{other}").count() == 0
    assert page.evaluate("window.__notReloaded") is True
