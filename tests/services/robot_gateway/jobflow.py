"""Building jobs in a given state through the real service layer (no shortcuts in the rows)."""

from __future__ import annotations

from sqlalchemy.orm import Session, sessionmaker

from services.common import jobs
from services.common.models import Job
from services.common.storage import LocalArtifactStore
from services.robot_gateway import service


def noop_dispatch(task: str, job_id: str, queue: str, priority: int) -> None:
    """The gateway is called directly in these tests; nothing is enqueued."""


def registration(status: str) -> jobs.RegistrationOutcome:
    return jobs.RegistrationOutcome(
        status=status, reasons=[] if status == "ok" else ["test"], mean_mm=0.05, max_mm=0.2,
        p95_mm=0.1, inlier_fraction=0.99, best_dz_mm=0.0, trust={}, T_model_curve=[],
        chosen_state={}, layers=[], timings_s={}, result={"status": status},
    )  # fmt: skip


def make_job(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    *,
    controller: str | None,
    status: str = "ok",
    modules: dict[str, str],
    order_id: str = "ORD-1",
) -> Job:
    """A job that went through registration (``status``) and planning with ``modules``.

    status ``failed`` stops after registration (the job is ``failed``)."""
    sub = jobs.Submission(
        order_id=order_id, case_id="CASE-1", arch="upper", stage=1, cell=None,
        controller=controller, priority=5, callback_url=None,
        model=jobs.InputFile.of_bytes(store, "model.ply", b"ply"),
        curve=jobs.InputFile.of_bytes(store, "curve.csv", b"1,2,3\n"),
    )  # fmt: skip
    with sessions() as session:
        job, _ = jobs.submit_job(
            session, sub, submitted_by=None, actor="test", idempotency_key=None,
            dispatch=noop_dispatch,
        )  # fmt: skip
    with sessions() as session:
        claim = jobs.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
    assert isinstance(claim, jobs.Claim)
    with sessions() as session:
        jobs.record_registration(
            session, store, claim, registration(status), [], elapsed_s=0.1,
            dispatch=noop_dispatch,
        )  # fmt: skip
    if status == "failed":
        with sessions() as session:
            return jobs.require_job(session, job.id)
    with sessions() as session:
        plan = jobs.claim_stage(session, job.id, "plan", lease_s=30, max_attempts=3)
    assert isinstance(plan, jobs.Claim)
    artifacts = [
        jobs.ArtifactData(f"{name}.mod", "text/plain", text.encode())
        for name, text in modules.items()
    ]
    with sessions() as session:
        done = jobs.record_toolpath(
            session, store, plan, {"cycle_time_s": 1.0}, list(modules), artifacts,
            elapsed_s=0.1, dispatch=noop_dispatch,
        )  # fmt: skip
    assert done is not None
    return done


def add_controller(sessions: sessionmaker[Session], **fields: object) -> None:
    with sessions() as session:
        service.add_controller(session, service.ControllerSpec(**fields))  # type: ignore[arg-type]
