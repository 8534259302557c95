"""Jobs in every state, made through the job service layer (the same calls the API, the worker
and the gateway make), for the dashboard tests and the browser tests."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from services.common import jobs
from services.common.models import Controller, Upload, utcnow
from services.common.storage import ArtifactStore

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


class Sent(list[tuple[str, str, str]]):
    """Records what the service layer enqueues (server-side tests run no broker consumer):
    (task, job id, queue); the priority of each send in ``priorities``."""

    def __init__(self) -> None:
        super().__init__()
        self.priorities: list[int] = []

    def __call__(self, task: str, job_id: str, queue: str, priority: int) -> None:
        self.append((task, job_id, queue))
        self.priorities.append(priority)


def add_controller(
    sessions: sessionmaker[Session], name: str = "cell1", protocol: str = "ftp"
) -> int:
    with sessions() as s:
        row = Controller(
            name=name, host="127.0.0.1", port=2121, protocol=protocol, remote_dir="/hd0a/jobs"
        )
        s.add(row)
        s.commit()
        return row.id


def submit(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    *,
    order_id: str,
    case_id: str = "CASE-1",
    arch: str = "upper",
    stage: int = 1,
    controller: str | None = None,
    model: tuple[str, bytes] = ("model.ply", b"ply\n"),
    curve: tuple[str, bytes] = ("curve.csv", CURVE_CSV),
    dispatch: jobs.Dispatch | None = None,
) -> str:
    sub = jobs.Submission(
        order_id=order_id,
        case_id=case_id,
        arch=arch,
        stage=stage,
        cell=None,
        controller=controller,
        priority=5,
        callback_url=None,
        model=jobs.InputFile.of_bytes(store, *model),
        curve=jobs.InputFile.of_bytes(store, *curve),
    )
    with sessions() as s:
        job, _ = jobs.submit_job(
            s, sub, submitted_by=None, actor="mes:test", idempotency_key=None,
            dispatch=dispatch or Sent(),
        )  # fmt: skip
        return job.id


def _claim(sessions: sessionmaker[Session], job_id: str, stage: str) -> jobs.Claim:
    with sessions() as s:
        claim = jobs.claim_stage(s, job_id, stage, lease_s=60, max_attempts=3)
    assert isinstance(claim, jobs.Claim), claim
    return claim


def fail(sessions: sessionmaker[Session], job_id: str, message: str, kind: str = "input") -> None:
    claim = _claim(sessions, job_id, "register")
    with sessions() as s:
        jobs.fail_stage(s, claim, kind=kind, message=message)


def outcome(
    status: str = "ok",
    *,
    mean: float = 0.042,
    maximum: float = 0.21,
    reasons: list[str] | None = None,
    curve: list[list[float]] | None = None,
    layers: list[dict[str, Any]] | None = None,
) -> jobs.RegistrationOutcome:
    layers = layers if layers is not None else [
        {"dz_mm": dz / 2, "mean_mm": 0.05 + abs(dz - 2) * 0.03, "max_mm": 0.3 + abs(dz - 2) * 0.1,
         "iterations": 12}
        for dz in range(8)
    ]  # fmt: skip
    return jobs.RegistrationOutcome(
        status=status,
        reasons=reasons or [],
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
        result={"registered_curve": curve or [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]},
    )


def register(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    job_id: str,
    result: jobs.RegistrationOutcome,
    *,
    elapsed_s: float = 3.5,
) -> None:
    claim = _claim(sessions, job_id, "register")
    with sessions() as s:
        jobs.record_registration(s, store, claim, result, [], elapsed_s=elapsed_s, dispatch=Sent())


def plan(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    job_id: str,
    *,
    module_name: str = "T1",
    module_text: str | None = None,
    path_json: bytes | None = None,
    summary: dict[str, Any] | None = None,
    status: str = "ok",
    reasons: tuple[str, ...] = (),
    extra: list[jobs.ArtifactData] | None = None,
) -> None:
    claim = _claim(sessions, job_id, "plan")
    text = (
        module_text
        if module_text is not None
        else MODULE_TEXT.format(name=module_name, job_id=job_id)
    )
    artifacts = [jobs.ArtifactData(f"{module_name}.mod", "text/plain", text.encode())]
    if path_json is not None:
        artifacts.append(jobs.ArtifactData("path.json", "application/json", path_json))
    artifacts += extra or []
    with sessions() as s:
        jobs.record_toolpath(
            s, store, claim, summary or {"cycle_time_s": 41.5, "n_points": 812}, [module_name],
            artifacts, elapsed_s=1.2, dispatch=Sent(), status=status, reasons=reasons,
        )  # fmt: skip


def fail_plan(sessions: sessionmaker[Session], store: ArtifactStore, job_id: str, message: str,
              kind: str = "robot_reach") -> None:  # fmt: skip
    """A registered job whose path stage fails (e.g. the arm cannot run it)."""
    register(sessions, store, job_id, outcome())
    claim = _claim(sessions, job_id, "plan")
    with sessions() as s:
        jobs.fail_stage(s, claim, kind=kind, message=message)


def needs_review(
    sessions: sessionmaker[Session], store: ArtifactStore, job_id: str, **plan_kw: Any
) -> None:
    register(
        sessions, store, job_id,
        outcome("needs_review", mean=0.31, maximum=1.4,
                reasons=["max distance 1.40 mm is above the 1.00 mm limit"]),
    )  # fmt: skip
    plan(sessions, store, job_id, **plan_kw)


def record_upload(
    sessions: sessionmaker[Session],
    job_id: str,
    controller_id: int,
    *,
    result: str,
    error: str | None = None,
    when: dt.datetime | None = None,
) -> None:
    """An upload record as the gateway writes it (issue 5)."""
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
