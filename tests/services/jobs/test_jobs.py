"""The job state machine and the service layer, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import time

import pytest
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from services.common.models import (
    Artifact,
    Controller,
    Job,
    JobEvent,
    Upload,
    WebhookDelivery,
)
from services.common.storage import ArtifactNotFoundError, LocalArtifactStore
from services.jobs import actions, messages, stages, states, submission, sweep, transfers
from services.jobs import repository as jobs_repo
from tests.support import jobs as factory
from tests.support.fixtures import Sent


def submit(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent, **overrides: object
) -> Job:
    submitted_by = str(overrides.pop("submitted_by", "k1"))
    fields: dict[str, object] = {"stage": 3, "model": ("model.ply", b"ply model bytes"),
                                 "curve": ("curve.csv", b"1,2,3\n"), **overrides}  # fmt: skip
    job_id = factory.submit(sessions, store, dispatch=sent, submitted_by=submitted_by, **fields)
    with sessions() as session:
        return jobs_repo.require(session, job_id)


def events(sessions: sessionmaker[Session], job_id: str) -> list[tuple[str | None, str]]:
    with sessions() as session:
        rows = session.scalars(
            select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id)
        )
        return [(e.from_state, e.to_state) for e in rows]


def outcome(status: str = "ok") -> stages.RegistrationOutcome:
    return factory.outcome(status, reasons=[] if status == "ok" else ["p95 above limit"])


def run_to_planning(sessions, store, sent, job_id: str, status: str = "ok") -> stages.Claim:  # type: ignore[no-untyped-def]
    assert factory.register(sessions, store, job_id, outcome(status), dispatch=sent)
    return factory.claim(sessions, job_id, "plan")


def finish_plan(  # type: ignore[no-untyped-def]
    sessions, store, sent, claim: stages.Claim, status: str = "ok", reasons: tuple[str, ...] = ()
) -> Job:
    path = factory.path_outcome(
        claim.job_id, modules={"T1": "MODULE T1\nENDMODULE\n"}, status=status, reasons=reasons
    )
    with sessions() as session:
        job = stages.record_toolpath(session, store, claim, path, elapsed_s=1.0, dispatch=sent)
    assert job is not None
    return job


def start_upload(session: Session, job_id: str, lease_s: float = 60) -> Job:
    return transfers.mark_upload_started(session, job_id, lease_s=lease_s)


def add_controller(sessions: sessionmaker[Session], name: str = "cell1") -> None:
    factory.add_controller(sessions, name)


def test_every_state_has_a_row_in_the_transition_table() -> None:
    assert set(states.TRANSITIONS) == set(states.STATES)
    for targets in states.TRANSITIONS.values():
        assert targets <= set(states.STATES)


def test_submit_stores_inputs_writes_event_and_enqueues_after_commit(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    assert sent == [(messages.REGISTER_TASK, job.id, "compute")]
    assert events(sessions, job.id) == [(None, "queued")]
    assert store.get(job.model_sha256) == b"ply model bytes"
    assert job.id.startswith("J") and len(job.id) <= 32


def test_the_inputs_are_found_by_their_artifact_rows_and_a_missing_row_is_named(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        model_key, curve_key = stages.input_keys(session, job)
        assert (store.get(model_key), store.get(curve_key)) == (b"ply model bytes", b"1,2,3\n")
        session.execute(delete(Artifact).where(Artifact.name == "input_curve.csv"))
        with pytest.raises(LookupError, match=f"job {job.id} has no artifact row for input_curve"):
            stages.input_keys(session, job)


def test_idempotency_key_and_order_stage_return_the_same_job(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    first = submit(sessions, store, sent, idempotency_key="abc")
    again = submit(sessions, store, sent, idempotency_key="abc")
    same_order = submit(sessions, store, sent)
    assert again.id == first.id == same_order.id
    with pytest.raises(submission.IdempotencyConflictError):
        submit(sessions, store, sent, idempotency_key="abc", stage=4)
    other_arch = submit(sessions, store, sent, arch="lower")
    assert other_arch.id != first.id
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 2
    assert len(sent) == 2


def test_an_order_of_another_submitter_is_refused_even_when_it_wins_the_race(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    sent: Sent,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    first = submit(sessions, store, sent, submitted_by="key-a")
    with pytest.raises(submission.OrderClaimedError, match="another API key"):
        submit(sessions, store, sent, submitted_by="key-b")
    # The other submitter's insert loses on the unique constraint (a concurrent submission
    # the first look did not see): still refused, never handed the first job.
    real_lookup = submission.jobs_repo.by_order_stage
    looks: list[str] = []

    def blind_first_look(*args: object) -> Job | None:
        looks.append("look")
        return None if len(looks) == 1 else real_lookup(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(submission.jobs_repo, "by_order_stage", blind_first_look)
    own_model = b"ply the other submitter's model"
    with pytest.raises(submission.OrderClaimedError):
        submit(sessions, store, sent, submitted_by="key-b", model=("m.ply", own_model))
    assert len(looks) == 2  # the insert was tried and lost
    with pytest.raises(ArtifactNotFoundError):  # nothing of the refused submission is kept
        store.get(hashlib.sha256(own_model).hexdigest())
    monkeypatch.undo()
    assert submit(sessions, store, sent, submitted_by="key-a").id == first.id
    with sessions() as session:
        assert session.scalars(select(Job.submitted_by)).all() == ["key-a"]
    assert len(sent) == 1


def test_unknown_cell_or_controller_is_refused_and_nothing_is_written(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    with pytest.raises(submission.UnknownReferenceError, match="unknown cell 'nope'"):
        submit(sessions, store, sent, cell="nope")
    with pytest.raises(submission.UnknownReferenceError, match="unknown controller 'robot9'"):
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
    assert [s[0] for s in sent] == [messages.REGISTER_TASK, messages.PLAN_TASK]


def test_with_controller_the_upload_task_is_sent_by_name_on_the_upload_queue(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finished = finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    assert finished.state == "ready" and finished.upload_state == "queued"
    assert sent[-1] == ("robot_gateway.upload_job", job.id, "upload")
    with sessions() as session:
        assert start_upload(session, job.id).state == "uploading"
        # A second message while the gateway's lease lives is refused: never two at once.
        with pytest.raises(states.InvalidTransitionError, match="another gateway holds it"):
            start_upload(session, job.id)
        assert transfers.mark_upload_finished(session, job.id, True, None).state == "done"
    assert events(sessions, job.id)[-2:] == [("ready", "uploading"), ("uploading", "done")]


def test_upload_failures_go_back_to_ready_then_fail_at_the_cap(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        for attempt in (1, 2):
            start_upload(session, job.id)
            after = transfers.mark_upload_finished(
                session, job.id, False, "connection refused", max_attempts=3
            )
            assert (after.state, after.upload_state, after.upload_attempts) == (
                "ready",
                "retrying",
                attempt,
            )
        start_upload(session, job.id)
        last = transfers.mark_upload_finished(session, job.id, False, "timeout", max_attempts=3)
    assert last.state == "failed"
    assert last.error == "upload to cell1 failed: timeout"


def test_a_final_upload_failure_fails_at_once(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        start_upload(session, job.id)
        failed = transfers.mark_upload_finished(session, job.id, False, "auth refused", final=True)
    assert failed.state == "failed" and failed.error_kind == "upload"


def test_the_upload_webhook_carries_every_attempt_record(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1", callback_url="http://127.0.0.1:9/hook")
    finish_plan(sessions, store, sent, run_to_planning(sessions, store, sent, job.id))
    with sessions() as session:
        start_upload(session, job.id)
        controller = session.scalars(select(Controller).where(Controller.name == "cell1")).one()
        session.add(
            Upload(
                job_id=job.id, controller_id=controller.id, attempt=1, protocol="ftp",
                remote_path="/HOME/trim/TRIM_X.mod", sha256="ab" * 32, bytes=1234,
                duration_s=0.25, result="ok",
            )
        )  # fmt: skip
        session.commit()
        transfers.mark_upload_finished(session, job.id, True, None)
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
    assert all(task != messages.UPLOAD_TASK for task, _, _ in sent)
    with sessions() as session, pytest.raises(states.InvalidTransitionError):
        start_upload(session, job.id)
    with sessions() as session:
        approved = actions.perform(session, "approve", job.id, actor="operator:ann", dispatch=sent)
    assert approved.state == "ready" and approved.approved_by == "operator:ann"
    assert sent[-1] == (messages.UPLOAD_TASK, job.id, "upload")
    with sessions() as session:
        assert start_upload(session, job.id).state == "uploading"


def test_a_path_that_needs_review_holds_an_ok_registration_until_approved(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    add_controller(sessions)
    job = submit(sessions, store, sent, controller="cell1")
    claim = run_to_planning(sessions, store, sent, job.id, "ok")
    held = finish_plan(sessions, store, sent, claim, "needs_review", ("deviates_from_design",))
    assert held.state == "needs_review" and held.path_status == "needs_review"
    assert not states.may_reach_robot(held)
    assert all(task != messages.UPLOAD_TASK for task, _, _ in sent)
    last = events(sessions, job.id)[-1]
    assert last == ("planning", "needs_review")
    with sessions() as session, pytest.raises(states.InvalidTransitionError):
        start_upload(session, job.id)
    with sessions() as session:
        approved = actions.perform(session, "approve", job.id, actor="operator:ann", dispatch=sent)
    assert approved.state == "ready" and states.may_reach_robot(approved)
    assert sent[-1] == (messages.UPLOAD_TASK, job.id, "upload")


def test_invalid_transitions_raise_and_change_nothing(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session, pytest.raises(states.InvalidTransitionError):
        actions.perform(session, "approve", job.id, actor="operator:ann", dispatch=sent)
    with sessions() as session, pytest.raises(states.InvalidTransitionError):
        actions.perform(session, "retry", job.id, actor="operator:ann", dispatch=sent)
    with sessions() as session, pytest.raises(states.JobNotFoundError):
        actions.perform(session, "cancel", "JNOPE", actor="operator:ann", dispatch=sent)
    assert events(sessions, job.id) == [(None, "queued")]


def test_a_second_claim_is_refused_while_the_lease_lives_and_taken_over_after(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        first = stages.claim_stage(session, job.id, "register", lease_s=0.5, max_attempts=3)
        second = stages.claim_stage(session, job.id, "register", lease_s=0.5, max_attempts=3)
    assert isinstance(first, stages.Claim)
    assert isinstance(second, stages.ClaimRefused) and second.retry_in_s is not None
    time.sleep(0.6)
    with sessions() as session:
        third = stages.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
    assert isinstance(third, stages.Claim) and third.attempt == 2
    # The first worker's late result is discarded: exactly one registration row.
    with sessions() as session:
        late = stages.record_registration(
            session, store, first, outcome(), [], elapsed_s=1, dispatch=sent
        )
        assert late is None
        assert stages.record_registration(
            session, store, third, outcome(), [], elapsed_s=1, dispatch=sent
        )
    assert ("registering", "registering") in events(sessions, job.id)


def test_a_registration_hands_the_plan_stage_to_its_worker_and_the_sweep_takes_it_back(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    sent.clear()
    won = factory.claim(sessions, job.id, "register")
    with sessions() as session:
        recorded = stages.record_registration(
            session, store, won, outcome(), [], elapsed_s=1, dispatch=sent, plan_lease_s=0.5
        )
    assert recorded is not None and sent == []  # nothing enqueued: the worker plans at once
    handed = stages.plan_claim(recorded)
    assert handed is not None and handed.attempt == 1
    with sessions() as session:
        other = stages.claim_stage(session, job.id, "plan", lease_s=30, max_attempts=3)
    assert isinstance(other, stages.ClaimRefused) and other.retry_in_s is not None
    # The worker died: once the lease runs out the sweep sends the plan stage once.
    with sessions() as session:
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
    time.sleep(0.6)
    with sessions() as session:
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == [job.id]
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
    assert sent == [(messages.PLAN_TASK, job.id, "compute")]
    taken = factory.claim(sessions, job.id, "plan")
    assert taken.attempt == 2
    assert finish_plan(sessions, store, sent, taken).state == "done"
    # The dead worker's late result is discarded.
    with sessions() as session:
        late = stages.record_toolpath(
            session, store, handed, factory.path_outcome(job.id), elapsed_s=1.0, dispatch=sent
        )
    assert late is None


def test_a_failed_registration_hands_no_plan_stage(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    won = factory.claim(sessions, job.id, "register")
    with sessions() as session:
        recorded = stages.record_registration(
            session, store, won, outcome("failed"), [], elapsed_s=1, dispatch=sent, plan_lease_s=30
        )
    assert recorded is not None and recorded.state == "failed"
    assert stages.plan_claim(recorded) is None


def test_the_attempt_cap_ends_a_crashing_job_failed(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    for _ in range(2):
        with sessions() as session:
            claim = stages.claim_stage(session, job.id, "register", lease_s=0.01, max_attempts=2)
        assert isinstance(claim, stages.Claim)
        time.sleep(0.05)
    with sessions() as session:
        refused = stages.claim_stage(session, job.id, "register", lease_s=0.01, max_attempts=2)
        final = jobs_repo.require(session, job.id)
    assert isinstance(refused, stages.ClaimRefused)
    assert final.state == "failed" and final.error_kind == "crashed"


def test_cancel_while_running_discards_the_worker_result(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        claim = stages.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, stages.Claim)
        actions.perform(session, "cancel", job.id, actor="operator:ann", dispatch=sent)
        assert (
            stages.record_registration(
                session, store, claim, outcome(), [], elapsed_s=1, dispatch=sent
            )
            is None
        )
        assert jobs_repo.require(session, job.id).state == "cancelled"


def test_retry_of_a_failed_job_clears_results_and_keeps_the_history(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    job = submit(sessions, store, sent)
    with sessions() as session:
        claim = stages.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, stages.Claim)
        stages.record_registration(
            session, store, claim, outcome("failed"), [], elapsed_s=1, dispatch=sent
        )
        failed = jobs_repo.require(session, job.id)
        assert failed.state == "failed" and "p95 above limit" in (failed.error or "")
    with sessions() as session:
        again = actions.perform(session, "retry", job.id, actor="operator:ann", dispatch=sent)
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
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
        row = jobs_repo.require(session, job.id)
        row.enqueued_at = row.enqueued_at - dt.timedelta(seconds=120)  # type: ignore[operator]
        session.commit()
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == [job.id]
        # Enqueued again just now: not again at the next sweep.
        assert sweep.requeue_stale(session, requeue_after_s=60, dispatch=sent) == []
    assert sent.count((messages.REGISTER_TASK, job.id, "compute")) == 2


def test_a_stage_stored_again_replaces_its_rows_of_the_same_names(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    from aligner_engine.pipeline import Artifact as EngineArtifact
    from services.common.models import Artifact

    job_id = factory.submit(sessions, store)

    def names_and_bytes() -> dict[str, bytes]:
        with sessions() as s:
            rows = s.scalars(
                select(Artifact).where(Artifact.job_id == job_id, Artifact.kind == "result")
            ).all()
            return {row.name: store.get(row.storage_key) for row in rows}

    first = [
        EngineArtifact("a.json", "application/json", b"1"),
        EngineArtifact("b.png", "image/png", b"2"),
    ]
    again = [
        EngineArtifact("a.json", "application/json", b"3"),
        EngineArtifact("c.csv", "text/csv", b"4"),
    ]
    for items in (first, again):
        with sessions() as s:
            job = jobs_repo.require(s, job_id)
            stages._store_artifacts(s, store, job, "result", items)
            s.commit()
    assert names_and_bytes() == {"a.json": b"3", "b.png": b"2", "c.csv": b"4"}
