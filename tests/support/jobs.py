"""The one job factory: jobs in any state, made through the job domain's own functions (the
calls the API, the worker and the gateway make), so no row is a shortcut."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from aligner_engine.pipeline import Artifact
from services.common.models import Controller, Job, Upload, utcnow
from services.common.storage import ArtifactStore
from services.jobs import messages, stages, submission
from services.jobs import repository as jobs_repo
from tests.support.fixtures import Sent

# A small closed curve and a module with the constructs the highlighter knows.
CURVE_CSV = b"x,y,z\n0,0,0\n1,0,0\n1,1,0\n0,1,0\n"
MODULE_TEXT = """MODULE {name}
  ! job {job_id}: trim line cut
  PERS tooldata tSpindle:=[FALSE,[[0,0,120],[1,0,0,0]],[1.2,[0,0,50],[1,0,0,0],0,0,0]];
  CONST speeddata vFeed:=[22,500,5000,1000];
  PROC main()
    ConfL \\Off;
    SetDO doSpindle, 1;
    WaitTime 2;
    MoveL [[1.000,2.000,3.000],[1,0,0,0],[0,0,0,0],[9E9,9E9,9E9,9E9,9E9,9E9]],
      vFeed, z1, tSpindle\\WObj:=wModel;
    TPWrite "cut done";
  ENDPROC
ENDMODULE
"""


def _or_recorder(dispatch: messages.Dispatch | None) -> messages.Dispatch:
    # Not `dispatch or Sent()`: an empty recorder is falsy.
    return Sent() if dispatch is None else dispatch


def add_controller(
    sessions: sessionmaker[Session], name: str = "cell1", protocol: str = "ftp"
) -> int:
    """A bare controller row (no transport behind it)."""
    with sessions() as s:
        row = Controller(
            name=name, host="127.0.0.1", port=2121, protocol=protocol, remote_dir="/hd0a/jobs"
        )
        s.add(row)
        s.commit()
        return row.id


def submission_of(
    store: ArtifactStore,
    *,
    order_id: str = "ORD-1",
    case_id: str = "CASE-1",
    arch: str = "upper",
    stage: int = 1,
    cell: str | None = None,
    controller: str | None = None,
    priority: int = 5,
    callback_url: str | None = None,
    model: tuple[str, bytes] = ("model.ply", b"ply\n"),
    curve: tuple[str, bytes] = ("curve.csv", CURVE_CSV),
) -> submission.Submission:
    return submission.Submission(
        order_id=order_id,
        case_id=case_id,
        arch=arch,
        stage=stage,
        cell=cell,
        controller=controller,
        priority=priority,
        callback_url=callback_url,
        model=submission.InputFile.of_bytes(store, *model),
        curve=submission.InputFile.of_bytes(store, *curve),
    )


def submit(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    *,
    dispatch: messages.Dispatch | None = None,
    submitted_by: str | None = None,
    idempotency_key: str | None = None,
    **fields: Any,
) -> str:
    """A queued job (``fields``: those of :func:`submission_of`); its id."""
    with sessions() as s:
        job, _ = submission.submit_job(
            s, store, submission_of(store, **fields), submitted_by=submitted_by, actor="mes:test",
            idempotency_key=idempotency_key, dispatch=_or_recorder(dispatch),
        )  # fmt: skip
        return job.id


def claim(sessions: sessionmaker[Session], job_id: str, stage: str) -> stages.Claim:
    with sessions() as s:
        won = stages.claim_stage(s, job_id, stage, lease_s=60, max_attempts=3)
    assert isinstance(won, stages.Claim), won
    return won


def fail(sessions: sessionmaker[Session], job_id: str, message: str, kind: str = "input") -> None:
    won = claim(sessions, job_id, "register")
    with sessions() as s:
        stages.fail_stage(s, won, kind=kind, message=message)


def outcome(
    status: str = "ok",
    *,
    mean: float = 0.042,
    maximum: float = 0.21,
    reasons: list[str] | None = None,
    curve: list[list[float]] | None = None,
    layers: list[dict[str, Any]] | None = None,
) -> stages.RegistrationOutcome:
    """A registration result row's columns (what ``from_result`` makes of an engine result)."""
    layers = layers if layers is not None else [
        {"dz_mm": dz / 2, "mean_mm": 0.05 + abs(dz - 2) * 0.03, "max_mm": 0.3 + abs(dz - 2) * 0.1,
         "iterations": 12}
        for dz in range(8)
    ]  # fmt: skip
    return stages.RegistrationOutcome(
        status=status,
        reasons=reasons if reasons is not None else ([] if status == "ok" else ["test"]),
        mean_mm=mean,
        max_mm=maximum,
        p95_mm=maximum * 0.8,
        inlier_fraction=0.97,
        best_dz_mm=1.0,
        trust={"curve_noise_mm": 0.01, "gap_fraction": 0.0, "margin": 2.5},
        T_model_curve=[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
        chosen_state={"value": "state 2"},
        layers=layers,
        timings_s={"search": 1.5, "icp": 0.8},
        result={
            "status": status,
            "registered_curve": curve or [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
        },
    )


def register(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    job_id: str,
    result: stages.RegistrationOutcome | None = None,
    *,
    elapsed_s: float = 3.5,
    dispatch: messages.Dispatch | None = None,
) -> Job | None:
    won = claim(sessions, job_id, "register")
    with sessions() as s:
        return stages.record_registration(
            s,
            store,
            won,
            result or outcome(),
            [],
            elapsed_s=elapsed_s,
            dispatch=_or_recorder(dispatch),
        )


def path_outcome(
    job_id: str,
    *,
    modules: dict[str, str] | None = None,
    path_json: bytes | None = None,
    status: str = "ok",
    reasons: tuple[str, ...] = (),
    summary: dict[str, Any] | None = None,
    extra: list[Artifact] | None = None,
) -> stages.PathOutcome:
    """A path stage's outcome with ``modules`` (name -> text; default one module ``T1``),
    ``summary`` (default: a cycle time and a target count) and ``extra`` artifacts."""
    modules = modules or {"T1": MODULE_TEXT.format(name="T1", job_id=job_id)}
    artifacts = [
        Artifact(f"{name}.mod", "text/plain", text.encode()) for name, text in modules.items()
    ]
    if path_json is not None:
        artifacts.append(Artifact("path.json", "application/json", path_json))
    artifacts += extra or []
    return stages.PathOutcome(
        summary=summary or {"cycle_time_s": 41.5, "n_points": 812}, modules=list(modules),
        artifacts=artifacts, status=status, reasons=reasons,
    )  # fmt: skip


def plan(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    job_id: str,
    *,
    module_name: str = "T1",
    module_text: str | None = None,
    modules: dict[str, str] | None = None,
    path_json: bytes | None = None,
    status: str = "ok",
    reasons: tuple[str, ...] = (),
    summary: dict[str, Any] | None = None,
    extra: list[Artifact] | None = None,
    dispatch: messages.Dispatch | None = None,
) -> Job | None:
    won = claim(sessions, job_id, "plan")
    if modules is None:
        text = (
            module_text
            if module_text is not None
            else MODULE_TEXT.format(name=module_name, job_id=job_id)
        )
        modules = {module_name: text}
    path = path_outcome(
        job_id, modules=modules, path_json=path_json, status=status, reasons=reasons,
        summary=summary, extra=extra,
    )  # fmt: skip
    with sessions() as s:
        return stages.record_toolpath(
            s, store, won, path, elapsed_s=1.2, dispatch=_or_recorder(dispatch)
        )


def fail_plan(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    job_id: str,
    message: str,
    kind: str = "robot_reach",
) -> None:
    """A registered job whose path stage fails (e.g. the cell's arm cannot run it)."""
    register(sessions, store, job_id, outcome())
    won = claim(sessions, job_id, "plan")
    with sessions() as s:
        stages.fail_stage(s, won, kind=kind, message=message)


def needs_review(
    sessions: sessionmaker[Session], store: ArtifactStore, job_id: str, **plan_kw: Any
) -> None:
    register(
        sessions, store, job_id,
        outcome("needs_review", mean=0.31, maximum=1.4,
                reasons=["max distance 1.40 mm is above the 1.00 mm limit"]),
    )  # fmt: skip
    plan(sessions, store, job_id, **plan_kw)


def built(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    *,
    controller: str | None,
    status: str = "ok",
    modules: dict[str, str] | None = None,
    order_id: str = "ORD-1",
) -> Job:
    """A job through registration (``status``) and planning with ``modules``: ``ready`` for its
    controller (``done`` without one, ``needs_review``, or ``failed`` after a failed
    registration)."""
    job_id = submit(sessions, store, order_id=order_id, controller=controller)
    register(sessions, store, job_id, outcome(status))
    if status != "failed":
        plan(sessions, store, job_id, modules=modules)
    with sessions() as s:
        return jobs_repo.require(s, job_id)


def record_upload(
    sessions: sessionmaker[Session],
    job_id: str,
    controller_id: int,
    *,
    result: str,
    error: str | None = None,
    when: dt.datetime | None = None,
) -> None:
    """An upload record as the gateway writes it."""
    start = when or utcnow()
    with sessions() as s:
        s.add(
            Upload(
                job_id=job_id, controller_id=controller_id, attempt=1, protocol="ftp",
                remote_path=f"/hd0a/jobs/{job_id}.mod", sha256="0" * 64, bytes=512,
                started_at=start, finished_at=start + dt.timedelta(seconds=1.5),
                duration_s=1.5, result=result, error_kind="rejected" if error else None,
                error=error, controller_answer=None,
            )
        )  # fmt: skip
        s.commit()


def read_scan(path: Path) -> tuple[str, bytes]:
    return path.name, path.read_bytes()
