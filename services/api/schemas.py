"""The API's resources: the contract the MES and the dashboard program against."""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from services.common.models import (
    ApiKey,
    Artifact,
    Cell,
    Job,
    JobEvent,
    RegistrationRecord,
    ToolpathRecord,
)
from services.jobs.states import JobState

Role = Literal["mes", "operator", "admin"]
API = "/api/v1"


SAFE_ID = r"^[\w.\-/]+$"


def _decimal_digits(value: Any) -> Any:
    # int() of text takes "1_0" (10), " 10", "+10", "10.0" and other scripts' digits: a stage
    # number that is not what the MES meant. Text must be the digits 0-9 and nothing else.
    if isinstance(value, str) and not re.fullmatch(r"[0-9]{1,18}", value):
        raise ValueError("must be a whole number written with the digits 0-9 only")
    return value


# An integer sent as text (form fields, query parameters): digits only.
DecimalInt = Annotated[int, BeforeValidator(_decimal_digits)]


class JobSubmission(BaseModel):
    """A job submission: the text fields and, in the same multipart body, the files model and
    curve."""

    model_config = ConfigDict(title="JobSubmission")

    order_id: str = Field(min_length=1, max_length=64, pattern=SAFE_ID)
    case_id: str = Field(min_length=1, max_length=64, pattern=SAFE_ID)
    arch: Literal["upper", "lower"]
    stage: DecimalInt = Field(ge=0, le=999, description="aligner stage number")
    cell: str | None = Field(default=None, min_length=1, max_length=64)
    controller: str | None = Field(default=None, min_length=1, max_length=64)
    priority: DecimalInt = Field(
        default=5,
        ge=0,
        le=9,
        description="0 is the most urgent, 9 the least; a worker takes the most urgent "
        "waiting job first (first come, first served within one priority)",
    )
    callback_url: str | None = Field(
        default=None,
        max_length=2048,
        description="http(s) URL the end of the job is POSTed to (Standard Webhooks signed); "
        "a public address, or one the service's ALIGNER_CALLBACK_ALLOW lists",
    )

    @classmethod
    def multipart_schema(cls) -> dict[str, Any]:
        """The OpenAPI schema of the whole multipart body: these fields and the two files."""
        schema = cls.model_json_schema()
        files = {
            "model": "dental model: .stl .ply .obj .pcd .xyz .3mf",
            "curve": "trim line: .csv .txt .xyz .pts .json .ply .obj (x,y,z[,nx,ny,nz])",
        }
        schema["properties"] = {
            **{
                name: {"type": "string", "format": "binary", "description": text}
                for name, text in files.items()
            },
            **schema["properties"],
        }
        schema["required"] = [*files, *schema["required"]]
        return schema


class Progress(BaseModel):
    stage: str | None = Field(description="register | plan | the end state")
    percent: float = Field(ge=0, le=100)


class JobError(BaseModel):
    kind: str | None = Field(
        description="input | registration | path_planning | crashed | time_limit | upload | ..."
    )
    message: str


class Scores(BaseModel):
    mean_mm: float | None
    max_mm: float | None
    p95_mm: float | None
    inlier_fraction: float | None


class RegistrationOut(BaseModel):
    status: Literal["ok", "needs_review", "failed"] | str
    reasons: list[Any]
    scores: Scores
    trust: dict[str, Any]
    T_model_curve: list[Any] = Field(description="4x4 row-major: curve frame -> model frame")
    chosen_state: dict[str, Any]
    best_dz_mm: float | None
    layers: list[Any] = Field(description="per z-layer search scores")
    timings_s: dict[str, Any]

    @classmethod
    def of(cls, row: RegistrationRecord) -> RegistrationOut:
        return cls(
            status=row.status,
            reasons=row.reasons,
            scores=Scores(
                mean_mm=row.mean_mm,
                max_mm=row.max_mm,
                p95_mm=row.p95_mm,
                inlier_fraction=row.inlier_fraction,
            ),
            trust=row.trust,
            T_model_curve=row.T_model_curve,
            chosen_state=row.chosen_state,
            best_dz_mm=row.best_dz_mm,
            layers=row.layers,
            timings_s=row.timings_s,
        )


class ToolpathOut(BaseModel):
    cycle_time_s: float | None
    n_points: int | None
    modules: list[Any]
    summary: dict[str, Any]

    @classmethod
    def of(cls, row: ToolpathRecord) -> ToolpathOut:
        return cls(
            cycle_time_s=row.cycle_time_s,
            n_points=row.n_points,
            modules=row.modules,
            summary=row.summary,
        )


class ArtifactOut(BaseModel):
    name: str
    kind: str = Field(description="input | registration | toolpath")
    media_type: str
    size: int
    sha256: str
    url: str

    @classmethod
    def of(cls, row: Artifact) -> ArtifactOut:
        return cls(
            name=row.name,
            kind=row.kind,
            media_type=row.media_type,
            size=row.size,
            sha256=row.sha256,
            url=f"{API}/jobs/{row.job_id}/artifacts/{row.name}",
        )


class JobLinks(BaseModel):
    self: str
    events: str
    uploads: str


class JobOut(BaseModel):
    id: str
    order_id: str
    case_id: str
    arch: Literal["upper", "lower"] | str
    stage: int
    cell: str | None
    controller: str | None
    priority: int
    callback_url: str | None
    state: JobState
    progress: Progress
    registration_status: str | None
    path_status: str | None = Field(
        description="the path stage's verdict: ok, or needs_review (see toolpath.summary.reasons)"
    )
    upload_state: str | None
    error: JobError | None
    attempts: int
    upload_attempts: int
    timings_s: dict[str, Any]
    model_filename: str
    curve_filename: str
    model_sha256: str
    curve_sha256: str
    approved_by: str | None
    approved_at: dt.datetime | None
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    registration: RegistrationOut | None
    toolpath: ToolpathOut | None
    artifacts: list[ArtifactOut]
    links: JobLinks

    @classmethod
    def of(cls, job: Job, *, detail: bool = True) -> JobOut:
        return cls(
            id=job.id,
            order_id=job.order_id,
            case_id=job.case_id,
            arch=job.arch,
            stage=job.stage,
            cell=job.cell,
            controller=job.controller,
            priority=job.priority,
            callback_url=job.callback_url,
            state=job.state,  # type: ignore[arg-type]
            progress=Progress(stage=job.progress_stage, percent=job.progress_pct or 0.0),
            registration_status=job.registration_status,
            path_status=job.path_status,
            upload_state=job.upload_state,
            error=JobError(kind=job.error_kind, message=job.error) if job.error else None,
            attempts=job.attempts,
            upload_attempts=job.upload_attempts,
            timings_s=job.timings_s or {},
            model_filename=job.model_filename,
            curve_filename=job.curve_filename,
            model_sha256=job.model_sha256,
            curve_sha256=job.curve_sha256,
            approved_by=job.approved_by,
            approved_at=job.approved_at,
            created_at=job.created_at,
            updated_at=job.updated_at,
            started_at=job.started_at,
            finished_at=job.finished_at,
            registration=RegistrationOut.of(job.registration)
            if detail and job.registration is not None
            else None,
            toolpath=ToolpathOut.of(job.toolpath) if detail and job.toolpath is not None else None,
            artifacts=[ArtifactOut.of(a) for a in job.artifacts] if detail else [],
            links=JobLinks(
                self=f"{API}/jobs/{job.id}",
                events=f"{API}/jobs/{job.id}/events",
                uploads=f"{API}/jobs/{job.id}/uploads",
            ),
        )


class JobPage(BaseModel):
    items: list[JobOut]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page")


class EventOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    at: dt.datetime
    from_state: str | None
    to_state: str
    reason: str
    actor: str

    @classmethod
    def of(cls, row: JobEvent) -> EventOut:
        return cls.model_validate(row)


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # Printable: the name is shown as the actor of every action taken with the key.
    name: str = Field(min_length=1, max_length=128, pattern=r"^[^\x00-\x1f\x7f]+$")
    role: Role


class KeyOut(BaseModel):
    id: str
    name: str
    role: str
    created_at: dt.datetime
    last_used_at: dt.datetime | None
    revoked_at: dt.datetime | None
    webhook_signing: Literal["own", "global"] = Field(
        description="own: the key's webhooks are signed with its own secret; global: with "
        "the service's ALIGNER_WEBHOOK_SECRET (keys created before keys had one)"
    )
    webhook_rotation_started_at: dt.datetime | None = Field(
        description="set while webhooks are signed with the previous secret too"
    )

    @classmethod
    def of(cls, row: ApiKey) -> KeyOut:
        return cls(
            id=row.id,
            name=row.name,
            role=row.role,
            created_at=row.created_at,
            last_used_at=row.last_used_at,
            revoked_at=row.revoked_at,
            webhook_signing="own" if row.webhook_secret_sealed else "global",
            webhook_rotation_started_at=row.webhook_rotation_started_at,
        )


class KeyCreated(KeyOut):
    key: str = Field(description="the full key; shown only in this response")
    webhook_secret: str = Field(
        description="signs the webhooks of this key's jobs (Standard Webhooks, whsec_...); "
        "shown only in this response"
    )


class WebhookSecretRotated(KeyOut):
    webhook_secret: str = Field(
        description="the new webhook secret; shown only in this response. Webhooks carry a "
        "signature with it and one with the previous secret until the rotation is finished"
    )


class CellIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    content: str = Field(min_length=1, max_length=1_000_000, description="cell profile TOML")
    filename: str = Field(default="cell.toml", min_length=1, max_length=255)


class CellOut(BaseModel):
    name: str
    filename: str
    sha256: str
    content: str
    created_at: dt.datetime
    updated_at: dt.datetime

    @classmethod
    def of(cls, row: Cell) -> CellOut:
        return cls(
            name=row.name,
            filename=row.filename,
            sha256=row.sha256,
            content=row.content,
            created_at=row.created_at,
            updated_at=row.updated_at,
        )


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    status: Literal["ready"]
    database: Literal["ok"]
    broker: Literal["ok"]
    artifact_store: Literal["ok"]
