"""`aligner jobs ...` against a live `aligner serve` (embedded: SQLite, a real Celery worker),
over HTTP only: jobs on a real scan followed to each end state, the exit codes of each, the
operator actions, the downloads checked, and the refusals as one clear line."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from aligner_cli import jobs_command
from services.jobs.actions import ACTIONS
from tests.support.chaos import running_service
from tests.support.processes import Service, judged_curves, write_case


@dataclass
class Live:
    service: Service
    model: Path
    curves: dict[str, Path]  # ok | review | failed

    def jobs(self, *argv: str, **env: str) -> subprocess.CompletedProcess[str]:
        """``aligner jobs ARGV`` with the service's URL and key from the environment."""
        return subprocess.run(
            [sys.executable, "-m", "aligner_cli", "jobs", *argv],
            env={**self.service.env, "ALIGNER_URL": self.service.base_url,
                 "ALIGNER_API_KEY": self.service.key, **env},
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip

    def submit(self, order_id: str, curve: str, *extra: str) -> subprocess.CompletedProcess[str]:
        return self.jobs(
            "submit", str(self.model), str(self.curves[curve]), "--order-id", order_id,
            "--case-id", "CASE-" + order_id, "--arch", "upper", "--stage", "3", *extra,
        )  # fmt: skip


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory, dental_dir: Path) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("jobs-client")
    model, curve = write_case(dental_dir / "iosseg_001_upper.ply", tmp / "case")
    curves = judged_curves(tmp / "case", curve)
    with running_service(tmp) as service:
        yield Live(service, model, curves)
    assert service.leftovers == []


def test_submit_wait_fetch_a_job_to_done(live: Live, tmp_path: Path) -> None:
    done = live.submit("CLI-OK", "ok", "--wait")
    assert done.returncode == 0, done.stderr
    job_id = done.stdout.split()[1].rstrip(":")
    # Progress: each state on stderr as it changes, the summary on stdout.
    progress = done.stderr.splitlines()
    assert progress[0] == f"submitted job {job_id}"
    seen = [line.split(": ", 1)[1].split()[0] for line in progress[1:]]
    assert seen[-1] == "done" and seen.index("done") > 0, done.stderr
    assert set(seen) <= {"queued", "registering", "planning", "ready", "done"}, done.stderr
    assert f"job {job_id}: done" in done.stdout and "registration ok" in done.stdout
    assert f"dashboard {live.service.base_url}/dashboard/jobs/{job_id}" in done.stdout

    shown = live.jobs("show", job_id, "--json")
    assert shown.returncode == 0, shown.stderr
    job = json.loads(shown.stdout)
    assert (job["id"], job["state"], job["uploads"]) == (job_id, "done", [])

    fetched = live.jobs("fetch", job_id, "--out", str(tmp_path / "out"), "--json")
    assert fetched.returncode == 0, fetched.stderr
    files = json.loads(fetched.stdout)
    outputs = {a["name"]: a for a in job["artifacts"] if a["kind"] != "input"}
    assert {f["name"] for f in files} == set(outputs) and outputs
    for item in files:
        data = Path(item["path"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == outputs[item["name"]]["sha256"]
    module = next(Path(f["path"]) for f in files if f["name"].endswith(".mod"))
    assert "ENDMODULE" in module.read_text()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(outputs)  # no temp

    listed = live.jobs("list", "--state", "done", "--json")
    assert listed.returncode == 0, listed.stderr
    assert job_id in [j["id"] for j in json.loads(listed.stdout)["items"]]
    table = live.jobs("list", "--order-id", "CLI-OK")
    assert table.returncode == 0 and job_id in table.stdout and "done" in table.stdout


def test_needs_review_exits_3_then_approve_or_cancel(live: Live) -> None:
    approved, cancelled = (live.submit(order, "review") for order in ("CLI-RV1", "CLI-RV2"))
    for submitted in (approved, cancelled):
        assert submitted.returncode == 0, submitted.stderr
    first, second = approved.stdout.strip(), cancelled.stdout.strip()
    for job_id in (first, second):
        waited = live.jobs("wait", job_id, "--json")
        assert waited.returncode == 3, waited.stderr
        assert json.loads(waited.stdout)["state"] == "needs_review"

    approve = live.jobs("approve", first)
    assert approve.returncode == 0, approve.stderr
    assert approve.stdout.strip() in (f"job {first}: ready", f"job {first}: done")
    assert live.jobs("wait", first).returncode == 0

    cancel = live.jobs("cancel", second, "--json")
    assert cancel.returncode == 0 and json.loads(cancel.stdout)["state"] == "cancelled"
    assert live.jobs("wait", second).returncode == 4
    again = live.jobs("approve", second)
    assert again.returncode == 2
    assert again.stderr.startswith("aligner: error: HTTP 409 invalid-state:"), again.stderr


def test_failed_exits_4_and_retry_runs_it_again(live: Live) -> None:
    failed = live.submit("CLI-FAIL", "failed", "--wait", "--json")
    assert failed.returncode == 4, failed.stderr
    job = json.loads(failed.stdout)
    assert job["state"] == "failed" and job["error"]["message"]
    retried = live.jobs("retry", job["id"], "--json")
    assert retried.returncode == 0, retried.stderr
    assert json.loads(retried.stdout)["state"] == "queued"
    assert live.jobs("wait", job["id"]).returncode == 4
    events = [e for e in job_events(live, job["id"]) if e["to_state"] == "queued"]
    assert [e["reason"] for e in events][-1] == "retry requested"


def job_events(live: Live, job_id: str) -> list[dict[str, str]]:
    import httpx

    response = httpx.get(
        f"{live.service.base_url}/api/v1/jobs/{job_id}/events",
        headers={"X-API-Key": live.service.key},
    )
    response.raise_for_status()
    return list(response.json())


def test_refusals_are_one_line_and_exit_2(live: Live, tmp_path: Path) -> None:
    wrong_key = live.jobs("show", "NOPE", ALIGNER_API_KEY="alk_nope_nope")
    assert wrong_key.returncode == 2 and wrong_key.stderr.startswith("aligner: error: HTTP 401")
    unknown = live.jobs("show", "NOPE")
    assert unknown.returncode == 2
    assert unknown.stderr.strip() == "aligner: error: HTTP 404 job-not-found: no job NOPE"
    bad_stage = live.submit("CLI-BAD", "ok", "--stage", "-1")
    assert bad_stage.returncode == 2 and "stage" in bad_stage.stderr
    assert bad_stage.stderr.startswith("aligner: error: HTTP 422 invalid-request:")
    model_txt = tmp_path / "model.txt"
    model_txt.write_text("not a mesh")
    wrong_type = live.jobs(
        "submit", str(model_txt), str(live.curves["ok"]), "--order-id", "CLI-BAD",
        "--case-id", "C", "--arch", "upper", "--stage", "1",
    )  # fmt: skip
    assert wrong_type.returncode == 2 and "HTTP 415" in wrong_type.stderr
    missing = live.jobs(
        "submit", str(tmp_path / "nope.ply"), str(live.curves["ok"]), "--order-id", "X",
        "--case-id", "C", "--arch", "upper", "--stage", "1",
    )  # fmt: skip
    assert missing.returncode == 2 and "cannot read" in missing.stderr
    for output in (wrong_key, unknown, bad_stage, wrong_type, missing):
        assert len(output.stderr.strip().splitlines()) == 1, output.stderr
    no_key = live.jobs("show", "NOPE", ALIGNER_API_KEY="")
    assert no_key.returncode == 2 and "--key" in no_key.stderr


def test_a_service_that_cannot_be_reached_exits_1(live: Live) -> None:
    from tests.support.processes import free_port

    url = f"http://127.0.0.1:{free_port()}"
    down = live.jobs("show", "X", "--url", url)
    assert down.returncode == 1 and f"cannot reach the service at {url}" in down.stderr
    # wait keeps trying while the service is away, up to its timeout
    waited = live.jobs("wait", "X", "--url", url, "--timeout", "1", "--interval", "0.2")
    assert waited.returncode == 1
    assert (
        waited.stderr.strip()
        .splitlines()[-1]
        .endswith("still unknown (service unreachable) after 1 s")
    )


def test_the_client_knows_every_operator_action() -> None:
    assert set(jobs_command.ACTIONS) == set(ACTIONS)
