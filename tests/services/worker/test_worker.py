"""The compute worker for real: a Celery worker process on Redis and PostgreSQL, the engine on
a case made from a real scan; redelivery after kill -9; a Redis restart with jobs queued."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from aligner_engine.io import read_curve, write_curve_json
from services.common.models import (
    Artifact,
    JobEvent,
    RegistrationRecord,
    ToolpathRecord,
    WorkerHeartbeat,
)
from tests.services.worker.conftest import Stack
from tests.support.processes import wait_for

END_STATES = {"done", "failed", "needs_review", "cancelled"}


def submit(
    stack: Stack,
    order_id: str,
    model: Path | None = None,
    curve: Path | None = None,
    priority: int = 5,
    cell: str | None = None,
) -> str:
    model_path, curve_path = model or stack.case[0], curve or stack.case[1]
    fields = {"order_id": order_id, "case_id": "iosseg_001", "arch": "upper", "stage": "1"}
    if cell is not None:
        fields["cell"] = cell
    response = stack.client.post(
        "/api/v1/jobs",
        data={**fields, "priority": str(priority)},
        files={
            "model": (model_path.name, model_path.read_bytes()),
            "curve": (curve_path.name, curve_path.read_bytes()),
        },
        headers=stack.headers,
    )
    assert response.status_code == 202, response.text
    return str(response.json()["id"])


def job(stack: Stack, job_id: str) -> dict:  # type: ignore[type-arg]
    return stack.client.get(f"/api/v1/jobs/{job_id}", headers=stack.headers).json()  # type: ignore[no-any-return]


def wait_end(stack: Stack, job_ids: list[str], timeout: float) -> dict[str, dict]:  # type: ignore[type-arg]
    def ended() -> dict[str, dict] | None:  # type: ignore[type-arg]
        states = {j: job(stack, j) for j in job_ids}
        return states if all(s["state"] in END_STATES for s in states.values()) else None

    try:
        return wait_for(ended, timeout, "jobs to end", step=0.3)  # type: ignore[return-value]
    except AssertionError:
        raise AssertionError(stack.worker.log()) from None


def count(stack: Stack, model: type, job_id: str | None = None, **where: str) -> int:
    with stack.sessions() as session:
        stmt = select(func.count()).select_from(model)
        if job_id is not None:
            stmt = stmt.where(model.job_id == job_id)  # type: ignore[attr-defined]
        for column, value in where.items():
            stmt = stmt.where(getattr(model, column) == value)
        return int(session.scalar(stmt) or 0)


def test_a_real_scan_goes_from_post_to_the_rapid_module(stack: Stack) -> None:
    job_id = submit(stack, "ORD-E2E")
    final = wait_end(stack, [job_id], timeout=120)[job_id]
    assert final["state"] == "done", final
    assert final["registration_status"] == "ok"
    assert final["registration"]["scores"]["mean_mm"] < 0.1
    assert final["progress"]["percent"] == 100.0
    assert final["toolpath"]["cycle_time_s"] > 0
    assert set(final["timings_s"]) == {"registration", "planning"}
    mods = [a for a in final["artifacts"] if a["name"].endswith(".mod")]
    assert len(mods) == 1
    module = stack.client.get(mods[0]["url"], headers=stack.headers)
    assert module.status_code == 200 and module.text.lstrip().startswith(("%%%", "MODULE"))
    assert "ENDMODULE" in module.text
    names = {a["name"] for a in final["artifacts"]}
    assert {"path.csv", "path.json", "registered_curve.csv", "joints.csv", "joints.png"} <= names
    assert "ConfL \\On;" in module.text
    events = stack.client.get(f"/api/v1/jobs/{job_id}/events", headers=stack.headers).json()
    assert [e["to_state"] for e in events] == ["queued", "registering", "planning", "ready", "done"]
    # The task that registered the job planned it too: no plan message went through the broker.
    log = stack.worker.log_path.read_text(errors="replace")
    assert f'"job": "{job_id}", "stage": "plan"' in log and "Task aligner.plan_job[" not in log


def test_a_model_the_engine_rejects_ends_failed_with_the_engine_message(
    stack: Stack, tmp_path: Path
) -> None:
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0 0\n")
    job_id = submit(stack, "ORD-BAD", model=broken)
    final = wait_end(stack, [job_id], timeout=60)[job_id]
    assert final["state"] == "failed"
    assert final["error"]["kind"] == "input"
    assert "broken.ply" in final["error"]["message"]
    assert count(stack, RegistrationRecord, job_id) == 0


def test_a_curve_over_the_point_limit_ends_failed_naming_its_count_and_the_limit(
    stack: Stack, tmp_path: Path
) -> None:
    # A JSON curve's points are not counted as the upload streams: the worker's reader
    # refuses it, before any registration work.
    points = read_curve(stack.case[1])
    dense = np.repeat(points, -(-50_001 // len(points)), axis=0)[:50_001]
    write_curve_json(tmp_path / "dense.json", dense)
    job_id = submit(stack, "ORD-DENSE", curve=tmp_path / "dense.json")
    final = wait_end(stack, [job_id], timeout=60)[job_id]
    assert final["state"] == "failed" and final["error"]["kind"] == "input"
    assert final["error"]["message"] == "dense.json: 50001 curve points, over the limit of 50000"
    assert count(stack, RegistrationRecord, job_id) == 0


def test_an_urgent_job_overtakes_the_jobs_waiting_before_it(stack: Stack, tmp_path: Path) -> None:
    # Jobs the engine rejects at once keep the test short; the order the worker takes them in
    # is the order of their "registering" events.
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0 0\n")
    stack.worker.stop()
    waiting = [submit(stack, f"ORD-LOW-{n}", model=broken, priority=9) for n in range(3)]
    normal = submit(stack, "ORD-NORMAL", model=broken, priority=5)
    urgent = submit(stack, "ORD-URGENT", model=broken, priority=0)
    stack.worker.start()
    wait_end(stack, [*waiting, normal, urgent], timeout=90)
    with stack.sessions() as session:
        taken = session.scalars(
            select(JobEvent.job_id).where(JobEvent.to_state == "registering").order_by(JobEvent.id)
        ).all()
    assert taken == [urgent, normal, *waiting]  # first come, first served within a priority
    assert job(stack, urgent)["priority"] == 0


def test_kill_9_mid_job_is_redelivered_and_completes_exactly_once(stack: Stack) -> None:
    job_ids = [submit(stack, f"ORD-K{i}") for i in range(3)]

    def running() -> bool:
        with stack.sessions() as session:
            from services.common.models import Job

            return bool(
                session.scalar(
                    select(func.count()).select_from(Job).where(Job.claim_token.is_not(None))
                )
            )

    wait_for(running, 60, "a job in progress", step=0.02)
    children = stack.worker.children()
    assert children, "no pool process to kill"
    import os
    import signal

    for pid in children:
        os.kill(pid, signal.SIGKILL)
    finals = wait_end(stack, job_ids, timeout=180)
    assert {s["state"] for s in finals.values()} == {"done"}, finals
    for job_id in job_ids:
        assert count(stack, RegistrationRecord, job_id) == 1
        assert count(stack, ToolpathRecord, job_id) == 1
        with stack.sessions() as session:
            mods = session.scalars(
                select(Artifact.name).where(Artifact.job_id == job_id, Artifact.name.like("%.mod"))
            ).all()
        assert len(mods) == 1
    with stack.sessions() as session:
        redelivered = session.scalars(
            select(JobEvent.job_id).where(JobEvent.reason.like("redelivered%"))
        ).all()
    assert redelivered, "the killed stage was not run again"


def test_a_worker_killed_and_restarted_under_its_name_is_seen_as_lost_once(
    stack: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    # What a killed worker had received but not claimed went with it; when a supervisor
    # restarts it at once its heartbeat row never ages, so its new process leaves the old
    # one's last beat behind for the sweep, which sends again what may have been held.
    name = stack.worker.name

    def rows() -> dict[str, int]:
        with stack.sessions() as session:
            return {r.name: r.pid for r in session.scalars(select(WorkerHeartbeat))}

    wait_for(lambda: name in rows(), 30, "the worker's heartbeat")
    old_pid = rows()[name]
    stack.worker.kill()
    caplog.set_level(logging.WARNING, logger="services.jobs.sweep")
    stack.worker.start()
    wait_for(lambda: f"{name}#{old_pid}" in caplog.text, 30, "the sweep finding the lost process")
    wait_for(lambda: set(rows()) == {name}, 30, "the lost process's row handled")
    assert rows()[name] != old_pid
    job_id = submit(stack, "ORD-AFTER-RESTART")
    assert wait_end(stack, [job_id], timeout=120)[job_id]["state"] == "done"


def test_restart_of_redis_with_jobs_queued_loses_nothing(stack: Stack) -> None:
    stack.worker.stop()
    job_ids = [submit(stack, f"ORD-R{i}") for i in range(3)]
    # Redis here keeps nothing on disk: the queued messages are gone after the restart.
    stack.redis.stop()
    stack.redis.start()
    stack.worker.start()
    finals = wait_end(stack, job_ids, timeout=180)
    assert {s["state"] for s in finals.values()} == {"done"}, finals
    for job_id in job_ids:
        assert count(stack, RegistrationRecord, job_id) == 1


def test_the_end_of_a_job_is_posted_signed_to_its_callback_url(stack: Stack) -> None:
    from standardwebhooks import Webhook

    from tests.support.receivers import Receiver

    receiver = Receiver(fail_first=1)  # the first POST fails: the sweep retries it
    try:
        model_path, curve_path = stack.case
        response = stack.client.post(
            "/api/v1/jobs",
            data={"order_id": "ORD-W", "case_id": "iosseg_001", "arch": "upper", "stage": "1",
                  "callback_url": receiver.url},
            files={"model": (model_path.name, model_path.read_bytes()),
                   "curve": (curve_path.name, curve_path.read_bytes())},
            headers=stack.headers,
        )  # fmt: skip
        job_id = response.json()["id"]
        assert wait_end(stack, [job_id], timeout=120)[job_id]["state"] == "done"
        wait_for(lambda: len(receiver.received) >= 2, 30, "the webhook retry", step=0.2)
        headers, body = receiver.received[-1]
        # The stack's key predates per-key secrets: signed with the global secret, the data
        # directory's own (none was configured).
        secret = stack.client.app.state.settings.webhook_secret.get_secret_value()  # type: ignore[attr-defined]
        payload = Webhook(secret.encode()).verify(body, headers)
        assert payload["event"] == "job.done" and payload["job_id"] == job_id
    finally:
        receiver.close()


def test_an_untrusted_registration_waits_for_review_with_its_path_then_approval_finishes_it(
    stack: Stack, dental_dir: Path, tmp_path: Path
) -> None:
    from tests.support.processes import write_case

    # 8 % outliers on the trim line: the engine's trust check asks for a review.
    model, curve = write_case(dental_dir / "iosseg_001_upper.ply", tmp_path, outlier_fraction=0.08)
    job_id = submit(stack, "ORD-REVIEW", model=model, curve=curve)
    held = wait_end(stack, [job_id], timeout=120)[job_id]
    assert held["state"] == "needs_review", (held["error"], held["registration_status"])
    assert held["registration"]["reasons"]
    assert any(a["name"].endswith(".mod") for a in held["artifacts"])  # the operator sees it
    approved = stack.client.post(f"/api/v1/jobs/{job_id}/approve", headers=stack.headers)
    assert approved.status_code == 200, approved.text
    assert (
        approved.json()["state"] == "done" and approved.json()["approved_by"] == "operator:line-1"
    )
    events = stack.client.get(f"/api/v1/jobs/{job_id}/events", headers=stack.headers).json()
    assert [e["to_state"] for e in events][-3:] == ["needs_review", "ready", "done"]


def test_a_registration_that_finds_no_fit_ends_failed_with_the_reason(
    stack: Stack, dental_dir: Path, tmp_path: Path
) -> None:
    from tests.support.processes import write_case

    model, curve = write_case(
        dental_dir / "iosseg_001_upper.ply", tmp_path, noise_sigma_mm=0.6, outlier_fraction=0.4
    )
    job_id = submit(stack, "ORD-NOFIT", model=model, curve=curve)
    final = wait_end(stack, [job_id], timeout=120)[job_id]
    assert final["state"] == "failed" and final["error"]["kind"] == "registration"
    assert final["error"]["message"].startswith("registration failed: no_fit")
    assert not any(a["name"].endswith(".mod") for a in final["artifacts"])


def test_task_processes_run_niced_so_the_api_keeps_the_cpu(stack: Stack) -> None:
    children = stack.worker.children()
    assert children, "the prefork pool has no process"
    assert stack.worker.proc is not None
    main_nice = os.getpriority(os.PRIO_PROCESS, stack.worker.proc.pid)
    # ALIGNER_CPU_NICE defaults to 10; only the task processes are niced.
    assert [os.getpriority(os.PRIO_PROCESS, pid) - main_nice for pid in children] == [10] * len(
        children
    )


def test_a_factory_line_with_tool_directions_and_a_gap_waits_for_review(
    stack: Stack, dental_dir: Path, tmp_path: Path
) -> None:
    # A trim line as dental CAD exports it (dense, scalloped, with a tool direction per point,
    # in its own frame) with a missing stretch: the worker re-reads the directions from the
    # store, turns them by the registration, bridges the gap and holds the job for review.
    import json

    import numpy as np
    from scipy.spatial import cKDTree

    from aligner_engine.io import read_model
    from tests.factory_lines import FactoryLineSpec, factory_line

    scan = dental_dir / "iosseg_001_upper.ply"
    line = factory_line(scan, FactoryLineSpec(missing_fraction=0.06, seed=11))
    model = read_model(scan)
    assert model.normals is not None
    normals = model.normals[cKDTree(model.points).query(line.curve_on_model)[1]]
    dirs = normals @ line.T_model_curve[:3, :3]  # into the curve's frame
    rows = [",".join(f"{v:.6f}" for v in (*p, *d)) for p, d in zip(line.curve, dirs, strict=True)]
    curve = tmp_path / "line_with_directions.csv"
    curve.write_text("\n".join(rows) + "\n")
    job_id = submit(stack, "ORD-FACTORY", model=scan, curve=curve)
    held = wait_end(stack, [job_id], timeout=120)[job_id]
    assert held["state"] == "needs_review", (held["error"], held["registration_status"])
    assert held["registration_status"] != "failed" and held["path_status"] == "needs_review"
    path_json = next(a for a in held["artifacts"] if a["name"] == "path.json")
    summary = json.loads(stack.client.get(path_json["url"], headers=stack.headers).text)["summary"]
    assert summary["reasons"] == ["bridged_gap"]
    assert summary["n_given_directions"] > 0.8 * summary["n_loop_points"]
    assert np.isfinite(summary["deviation_max_mm"])


def test_a_cell_whose_arm_cannot_run_the_path_fails_the_job_naming_target_and_axis(
    stack: Stack,
) -> None:
    from services.common.cells import upsert_cell

    default = Path(__file__).resolve().parents[3] / "examples" / "cells" / "default.toml"
    far = default.read_text().replace(
        "xyz_mm = [750.0, 0.0, 1000.0]", "xyz_mm = [2750.0, 0.0, 1000.0]"
    )
    with stack.sessions() as session:
        upsert_cell(session, name="far-cell", filename="far.toml", content=far)
    job_id = submit(stack, "ORD-FAR", cell="far-cell")
    final = wait_end(stack, [job_id], timeout=120)[job_id]
    assert final["state"] == "failed", final
    assert final["error"]["kind"] == "robot_reach"
    message = final["error"]["message"]
    assert "\n" not in message
    assert message.startswith("target 0: out of the IRB1600-6/1.2's reach")
    assert count(stack, Artifact, job_id, name="TRIM_" + job_id + ".mod") == 0
