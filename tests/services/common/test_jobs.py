"""The job state machine and the service layer, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
import time

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from services.common import jobs
from services.common.models import Controller, Job, JobEvent, Upload, WebhookDelivery
from services.common.storage import LocalArtifactStore
from tests.services.common.conftest import Sent


def submission(store: LocalArtifactStore, **overrides: object) -> jobs.Submission:
    values: dict[str, object] = dict(
        order_id="ORD-1",
        case_id="CASE-1",
        arch="upper",
        stage=3,
        cell=None,
        controller=None,
        priority=5,
        callback_url=None,
        model=jobs.InputFile.of_bytes(store, "model.ply", b"ply model bytes"),
        curve=jobs.InputFile.of_bytes(store, "curve.csv", b"1,2,3\n"),
    )
    values.update(overrides)
    return jobs.Submission(**values)  # type: ignore[arg-type]


def submit(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent, **overrides: object
) -> Job:
    key = overrides.pop("idempotency_key", None)
    with sessions() as session:
        job, _ = jobs.submit_job(
            session,
            submission(store, **overrides),
            submitted_by="k1",
            actor="mes:test",
            idempotency_key=key,  # type: ignore[arg-type]
            dispatch=sent,
        )
    return job


def events(sessions: sessionmaker[Session], job_id: str) -> list[tuple[str | None, str]]:
    with sessions() as session:
        rows = session.scalars(
            select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id)
        )
        return [(e.from_state, e.to_state) for e in rows]


def outcome(status: str = "ok") -> jobs.RegistrationOutcome:
    return jobs.RegistrationOutcome(
        status=status,
        reasons=[] if status == "ok" else ["p95 above limit"],
        mean_mm=0.05,
        max_mm=0.2,
        p95_mm=0.1,
        inlier_fraction=0.99,
        best_dz_mm=0.0,
        trust={"margin": 1.0},
        T_model_curve=[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
        chosen_state={"value": "h0"},
        layers=[],
        timings_s={"total": 0.3},
        result={"status": status},
    )


def run_to_planning(sessions, store, sent, job_id: str, status: str = "ok") -> jobs.Claim:  # type: ignore[no-untyped-def]
    with sessions() as session:
        claim = jobs.claim_stage(session, job_id, "register", lease_s=30, max_attempts=3)
    assert isinstance(claim, jobs.Claim)
    with sessions() as session:
        assert jobs.record_registration(
            session, store, claim, outcome(status), [], elapsed_s=0.3, dispatch=sent
        )
    with sessions() as session:
        plan = jobs.claim_stage(session, job_id, "plan", lease_s=30, max_attempts=3)
    assert isinstance(plan, jobs.Claim)
    return plan


def finish_plan(  # type: ignore[no-untyped-def]
    sessions, store, sent, claim: jobs.Claim, status: str = "ok", reasons: tuple[str, ...] = ()
) -> Job:
    artifacts = [jobs.ArtifactData("T1.mod", "text/plain", b"MODULE T1\nENDMODULE\n")]
    with sessions() as session:
        job = jobs.record_toolpath(
            session, store, claim, {"cycle_time_s": 42.0}, ["T1"], artifacts,
            elapsed_s=1.0, dispatch=sent, status=status, reasons=reasons,
        )  # fmt: skip
    assert job is not None
    return job


def add_controller(sessions: sessionmaker[Session], name: str = "cell1") -> None:
    with sessions() as session:
        session.add(Controller(name=name, host="127.0.0.1", port=21, protocol="ftp"))
        session.commit()


def test_every_state_has_a_row_in_the_transition_table() -> None:
    assert set(jobs.TRANSITIONS) == set(jobs.STATES)
    for targets in jobs.TRANSITIONS.values():
        assert targets <= set(jobs.STATES)


def test_submit_stores_inputs_writes_event_and_enqueues_after_commit(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    assert sent == [(jobs.REGISTER_TASK, job.id, "compute")]
    assert events(sessions, job.id) == [(None, "queued")]
    assert store.get(job.model_sha256) == b"ply model bytes"
    assert job.id.startswith("J") and len(job.id) <= 32


def test_idempotency_key_and_order_stage_return_the_same_job(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    first = submit(sessions, store, sent, idempotency_key="abc")
    again = submit(sessions, store, sent, idempotency_key="abc")
    same_order = submit(sessions, store, sent)
    assert again.id == first.id == same_order.id
    with pytest.raises(jobs.IdempotencyConflictError):
        submit(sessions, store, sent, idempotency_key="abc", stage=4)
    other_arch = submit(sessions, store, sent, arch="lower")
    assert other_arch.id != first.id
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 2
    assert len(sent) == 2


def test_unknown_cell_or_controller_is_refused_and_nothing_is_written(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    with pytest.raises(jobs.UnknownReferenceError, match="unknown cell 'nope'"):
        submit(sessions, store, sent, cell="nope")
    with pytest.raises(jobs.UnknownReferenceError, match="unknown controller 'robot9'"):
        submit(sessions, store, sent, controller="robot9")
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 0
    assert sent == []


def test_full_flow_without_controller_ends_done_with_every_event(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    plan = run_to_planning(sessions, store, sent, job.id)
    done = finish_plan(sessions, store, sent, plan)
    assert done.state == "done"
    assert events(sessions, job.id) == [
        (None, "queued"),
        ("queued", "registering"),
        ("registering", "planning"),
        ("planning", "ready"),
        ("ready", "done"),
    ]
    assert [s[0] for s in sent] == [jobs.REGISTER_TASK, jobs.PLAN_TASK]


def test_with_controller_the_upload_task_is_sent_by_name_on_the_upload_queue(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finished = finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    assert finished.state == "ready" and finished.upload_state == "queued"
    assert sent[-1] == ("robot_gateway.upload_job", job.id, "upload")
    with sessions() as session:
        assert jobs.mark_upload_started(session, job.id).state == "uploading"
        # A redelivered gateway task calling it again is harmless.
        assert jobs.mark_upload_started(session, job.id).state == "uploading"
        assert jobs.mark_upload_finished(session, job.id, True, None).state == "done"
    assert events(sessions, job.id)[-2:] == [("ready", "uploading"), ("uploading", "done")]


def test_upload_failures_go_back_to_ready_then_fail_at_the_cap(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        for attempt in (1, 2):
            jobs.mark_upload_started(session, job.id)
            after = jobs.mark_upload_finished(
                session, job.id, False, "connection refused", max_attempts=3
            )
            assert (after.state, after.upload_state, after.upload_attempts) == (
                "ready",
                "retrying",
                attempt,
            )
        jobs.mark_upload_started(session, job.id)
        last = jobs.mark_upload_finished(session, job.id, False, "timeout", max_attempts=3)
    assert last.state == "failed"
    assert last.error == "upload to cell1 failed: timeout"


def test_a_final_upload_failure_fails_at_once(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        jobs.mark_upload_started(session, job.id)
        failed = jobs.mark_upload_finished(session, job.id, False, "auth refused", final=True)
    assert failed.state == "failed" and failed.error_kind == "upload"


def test_the_upload_webhook_carries_every_attempt_record(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1", callback_url="http://127.0.0.1:9/hook")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        jobs.mark_upload_started(session, job.id)
        controller = session.scalars(select(Controller).where(Controller.name == "cell1")).one()
        session.add(
            Upload(
                job_id=job.id, controller_id=controller.id, attempt=1, protocol="ftp",
                remote_path="/HOME/trim/TRIM_X.mod", sha256="ab" * 32, bytes=1234,
                duration_s=0.25, result="ok",
            )
        )  # fmt: skip
        session.commit()
        jobs.mark_upload_finished(session, job.id, True, None)
        [delivery] = session.scalars(
            select(WebhookDelivery).where(
                WebhookDelivery.job_id == job.id, WebhookDelivery.event == "upload.finished"
            )
        ).all()
    body = json.loads(delivery.body)
    assert body["ok"] is True and body["controller"] == "cell1"
    [record] = body["uploads"]
    assert (record["protocol"], record["remote_path"], record["bytes"], record["result"]) == (
        "ftp",
        "/HOME/trim/TRIM_X.mod",
        1234,
        "ok",
    )
    assert record["sha256"] == "ab" * 32 and record["duration_s"] == 0.25


def test_needs_review_never_reaches_the_gateway_until_approved(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    held = finish_plan(
        sessions, store, sent, run_to_planning(sessions, store, sent, job.id, "needs_review")
    )
    assert held.state == "needs_review"
    assert all(task != jobs.UPLOAD_TASK for task, _, _ in sent)
    with sessions() as session, pytest.raises(jobs.InvalidTransitionError):
        jobs.mark_upload_started(session, job.id)
    with sessions() as session:
        approved = jobs.approve_job(session, job.id, actor="operator:ann", dispatch=sent)
    assert approved.state == "ready" and approved.approved_by == "operator:ann"
    assert sent[-1] == (jobs.UPLOAD_TASK, job.id, "upload")
    with sessions() as session:
        assert jobs.mark_upload_started(session, job.id).state == "uploading"


def test_a_path_that_needs_review_holds_an_ok_registration_until_approved(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    claim = run_to_planning(sessions, store, sent, job.id, "ok")
    held = finish_plan(sessions, store, sent, claim, "needs_review", ("deviates_from_design",))
    assert held.state == "needs_review" and held.path_status == "needs_review"
    assert not jobs.may_reach_robot(held)
    assert all(task != jobs.UPLOAD_TASK for task, _, _ in sent)
    last = events(sessions, job.id)[-1]
    assert last == ("planning", "needs_review")
    with sessions() as session, pytest.raises(jobs.InvalidTransitionError):
        jobs.mark_upload_started(session, job.id)
    with sessions() as session:
        approved = jobs.approve_job(session, job.id, actor="operator:ann", dispatch=sent)
    assert approved.state == "ready" and jobs.may_reach_robot(approved)
    assert sent[-1] == (jobs.UPLOAD_TASK, job.id, "upload")


def test_invalid_transitions_raise_and_change_nothing(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session, pytest.raises(jobs.InvalidTransitionError):
        jobs.approve_job(session, job.id, actor="operator:ann", dispatch=sent)
    with sessions() as session, pytest.raises(jobs.InvalidTransitionError):
        jobs.retry_job(session, job.id, actor="operator:ann", dispatch=sent)
    with sessions() as session, pytest.raises(jobs.JobNotFoundError):
        jobs.cancel_job(session, "JNOPE", actor="operator:ann")
    assert events(sessions, job.id) == [(None, "queued")]


def test_a_second_claim_is_refused_while_the_lease_lives_and_taken_over_after(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        first = jobs.claim_stage(session, job.id, "register", lease_s=0.5, max_attempts=3)
        second = jobs.claim_stage(session, job.id, "register", lease_s=0.5, max_attempts=3)
    assert isinstance(first, jobs.Claim)
    assert isinstance(second, jobs.ClaimRefused) and second.retry_in_s is not None
    time.sleep(0.6)
    with sessions() as session:
        third = jobs.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
    assert isinstance(third, jobs.Claim) and third.attempt == 2
    # The first worker's late result is discarded: exactly one registration row.
    with sessions() as session:
        late = jobs.record_registration(
            session, store, first, outcome(), [], elapsed_s=1, dispatch=sent
        )
        assert late is None
        assert jobs.record_registration(
            session, store, third, outcome(), [], elapsed_s=1, dispatch=sent
        )
    assert ("registering", "registering") in events(sessions, job.id)


def test_the_attempt_cap_ends_a_crashing_job_failed(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    for _ in range(2):
        with sessions() as session:
            claim = jobs.claim_stage(session, job.id, "register", lease_s=0.01, max_attempts=2)
        assert isinstance(claim, jobs.Claim)
        time.sleep(0.05)
    with sessions() as session:
        refused = jobs.claim_stage(session, job.id, "register", lease_s=0.01, max_attempts=2)
        final = jobs.require_job(session, job.id)
    assert isinstance(refused, jobs.ClaimRefused)
    assert final.state == "failed" and final.error_kind == "crashed"


def test_cancel_while_running_discards_the_worker_result(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        claim = jobs.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, jobs.Claim)
        jobs.cancel_job(session, job.id, actor="operator:ann")
        assert (
            jobs.record_registration(
                session, store, claim, outcome(), [], elapsed_s=1, dispatch=sent
            )
            is None
        )
        assert jobs.require_job(session, job.id).state == "cancelled"


def test_retry_of_a_failed_job_clears_results_and_keeps_the_history(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        claim = jobs.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, jobs.Claim)
        jobs.record_registration(
            session, store, claim, outcome("failed"), [], elapsed_s=1, dispatch=sent
        )
        failed = jobs.require_job(session, job.id)
        assert failed.state == "failed" and "p95 above limit" in (failed.error or "")
    with sessions() as session:
        again = jobs.retry_job(session, job.id, actor="operator:ann", dispatch=sent)
        assert again.state == "queued" and again.error is None and again.registration is None
    plan = run_to_planning(sessions, store, sent, job.id)
    assert finish_plan(sessions, store, sent, plan).state == "done"
    history = events(sessions, job.id)
    assert history.count(("queued", "registering")) == 2 and ("failed", "queued") in history


def test_webhook_outbox_rows_are_written_with_the_end_states(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent, callback_url="http://127.0.0.1:9/hook")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        rows = session.scalars(select(WebhookDelivery).where(WebhookDelivery.job_id == job.id))
        assert [(r.event, r.state) for r in rows] == [("job.done", "pending")]


def test_requeue_stale_sends_again_jobs_the_broker_lost(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        assert jobs.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
        row = jobs.require_job(session, job.id)
        row.enqueued_at = row.enqueued_at - dt.timedelta(seconds=120)  # type: ignore[operator]
        session.commit()
        assert jobs.requeue_stale(session, requeue_after_s=60, dispatch=sent) == [job.id]
        # Enqueued again just now: not again at the next sweep.
        assert jobs.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
    assert sent.count((jobs.REGISTER_TASK, job.id, "compute")) == 2
