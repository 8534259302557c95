"""The gateway's service layer: connecting to a controller (its test) and sending a job.

Only the gateway runs this: it reaches the cell network and reads robot credentials. The
controller records themselves are ``services.common.controllers``. The Celery tasks and the
gateway's CLI commands call these; repositories query, this module commits.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.common import controllers, metrics, paths
from services.common.controllers import ControllerError, require_controller
from services.common.models import Controller, Job, Upload, utcnow
from services.common.repositories import artifacts as artifacts_repo
from services.common.repositories import uploads as uploads_repo
from services.common.storage import ArtifactStore
from services.jobs import messages, transfers
from services.jobs import repository as jobs_repo
from services.jobs.states import InvalidTransitionError, may_reach_robot
from services.robot_gateway.credentials import load_credentials
from services.robot_gateway.locks import file_controller_lock, redis_controller_lock
from services.robot_gateway.settings import GatewaySettings
from services.robot_gateway.transport import (
    ControllerStatus,
    ControllerTransport,
    Endpoint,
    RemoteEntry,
    TlsPolicy,
)
from services.robot_gateway.uploader import (
    AttemptRecord,
    RetryPolicy,
    UploadOutcome,
    UploadTarget,
    upload_modules,
)

log = logging.getLogger(__name__)


def endpoint_of(row: Controller, rules: controllers.CredentialRules) -> Endpoint:
    """The record + its credentials (env vars or secrets file ``rules`` allow) -> an
    Endpoint. Raises CredentialsError."""
    creds = load_credentials(
        username_env=row.username_env,
        password_env=row.password_env,
        secrets_file=row.secrets_file,
        rules=rules,
    )
    tls = TlsPolicy(
        verify=row.tls_verify == "verify",
        fingerprint_sha256=row.tls_fingerprint_sha256 if row.tls_verify == "pinned" else None,
    )
    return Endpoint(
        host=row.host,
        port=row.port,
        username=creds.username,
        password=creds.password,
        connect_timeout_s=row.connect_timeout_s,
        io_timeout_s=row.io_timeout_s,
        tls=tls,
        ftps=row.protocol == "ftps",
    )


def transport_class(protocol: str) -> type[ControllerTransport]:
    if protocol in ("ftp", "ftps"):
        from services.robot_gateway.ftp import FtpTransport

        return FtpTransport
    if protocol == "sftp":
        from services.robot_gateway.sftp import SftpTransport

        return SftpTransport
    if protocol == "rws1":
        from services.robot_gateway.rws1 import Rws1Transport

        return Rws1Transport
    if protocol == "rws2":
        from services.robot_gateway.rws2 import Rws2Transport

        return Rws2Transport
    raise ControllerError(f"unknown protocol {protocol!r}")


@dataclass(frozen=True)
class ControllerCheck:
    """What a connection test found (stored on the controller row as ``check_result``)."""

    ok: bool
    status: ControllerStatus | None
    entries: list[RemoteEntry]
    error_kind: str | None = None
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        status = self.status
        return {
            "ok": self.ok,
            "controller_state": status.controller_state if status else None,
            "execution_state": status.execution_state if status else None,
            "operation_mode": status.operation_mode if status else None,
            "entries": [asdict(e) for e in self.entries],
            "error_kind": self.error_kind,
            "error": self.error,
        }


def check_controller(
    session: Session, name: str, rules: controllers.CredentialRules
) -> ControllerCheck:
    """Connect, read the controller state, list the remote directory; the result is stored on
    the controller row. Credentials ``rules`` forbid are refused before any connection.
    Raises ControllerError for an unknown name."""
    from services.robot_gateway.credentials import CredentialsError
    from services.robot_gateway.transport import TransportError

    row = require_controller(session, name)
    try:
        transport = transport_class(row.protocol)(endpoint_of(row, rules))
        with transport:
            status = transport.status()
            try:
                entries = transport.list_dir(row.remote_dir)
            except TransportError:
                entries = []  # the directory is made on the first upload
        check = ControllerCheck(True, status, entries)
    except CredentialsError as exc:
        check = ControllerCheck(False, None, [], "credentials", str(exc))
    except TransportError as exc:
        check = ControllerCheck(False, None, [], exc.kind, str(exc))
    controllers.record_check(session, name, ok=check.ok, result=check.to_json())
    return check


# --- sending a job --------------------------------------------------------------------------


class NotEligibleError(Exception):
    """The job must not go to a robot (state, registration status, approval)."""


def check_eligible(job: Job) -> None:
    """Only ``ready``/``uploading`` jobs whose registration is ``ok`` or that an operator
    approved; a failed or unreviewed job never reaches a robot."""
    if job.state not in ("ready", "uploading"):
        raise NotEligibleError(f"job {job.id} is {job.state}, not ready")
    if not may_reach_robot(job):
        raise NotEligibleError(
            f"job {job.id} registration is {job.registration_status}, path is"
            f" {job.path_status}, and nobody approved it"
        )
    if not job.controller:
        raise NotEligibleError(f"job {job.id} names no controller")


def job_modules(session: Session, store: ArtifactStore, job: Job) -> list[tuple[str, str]]:
    """The job's RAPID modules (name, text), main first, from its toolpath artifacts."""
    names = list(job.toolpath.modules) if job.toolpath is not None else []
    if not names:
        raise NotEligibleError(f"job {job.id} has no RAPID module")
    modules = []
    for name in names:
        artifact = artifacts_repo.get(session, job.id, f"{name}.mod")
        if artifact is None:
            raise NotEligibleError(f"job {job.id} has no artifact {name}.mod")
        modules.append((name, store.get(artifact.storage_key).decode("utf-8")))
    return modules


def controller_lock(
    settings: GatewaySettings, controller: str
) -> Callable[[], AbstractContextManager[object]]:
    url = settings.redis_lock_url
    if url:
        return lambda: redis_controller_lock(
            url, controller, settings.lock_ttl_s, settings.lock_wait_s
        )
    directory = Path(settings.data_dir) / "locks"
    return lambda: file_controller_lock(directory, controller, settings.lock_wait_s)


def gateway_module_names(session: Session, controller_id: int) -> frozenset[str]:
    """Main modules this gateway put on the controller (its ``ok`` upload records): the only
    ones, with their parts, it may unload to make room for another job's module."""
    names = set()
    for remote_path in uploads_repo.ok_remote_paths(session, controller_id):
        base = remote_path.rsplit("/", 1)[-1]
        if base.endswith(paths.MODULE_EXTENSION):
            names.add(base[: -len(paths.MODULE_EXTENSION)])
    return frozenset(names)


def record_attempt(
    session: Session, job_id: str, controller_id: int, record: AttemptRecord
) -> Upload:
    previous = len(
        [u for u in uploads_repo.for_job(session, job_id) if u.controller_id == controller_id]
    )
    row = Upload(
        job_id=job_id,
        controller_id=controller_id,
        attempt=previous + 1,
        protocol=record.protocol,
        remote_path=record.remote_path,
        sha256=record.sha256,
        bytes=record.bytes,
        started_at=record.started_at,
        finished_at=record.started_at + dt.timedelta(seconds=record.duration_s),
        duration_s=record.duration_s,
        result=record.result,
        error_kind=record.error_kind,
        error=record.error,
        controller_answer=record.controller_answer,
    )
    session.add(row)
    session.commit()
    return row


def send_job(
    sessions: Callable[[], Session],
    store: ArtifactStore,
    settings: GatewaySettings,
    job_id: str,
    *,
    dispatch: messages.Dispatch,
    sleep: Callable[[float], None] | None = None,
) -> tuple[str, UploadOutcome | None]:
    """The whole upload of one job; returns (what happened, outcome).

    ``"refused"``: not eligible, nothing sent (the job is failed if it was uploading);
    ``"done"``; ``"retry"``: transient failure, job back to ``ready`` and its upload sent
    again through ``dispatch`` after ``settings.requeue_countdown_s``; ``"failed"``.
    """
    import time

    with sessions() as session:
        job = jobs_repo.require(session, job_id)
        if job.enqueued_at is not None:
            waited = (utcnow() - job.enqueued_at).total_seconds()
            metrics.QUEUE_WAIT.labels(messages.UPLOAD_QUEUE).observe(max(waited, 0.0))
        try:
            check_eligible(job)
            controller = require_controller(session, job.controller or "")
            modules = job_modules(session, store, job)
            target = UploadTarget(
                controller=controller.name,
                protocol=controller.protocol,
                remote_dir=controller.remote_dir,
                rapid_task=controller.rapid_task,
                load=controller.load_after_upload,
                owned_module_prefix=settings.owned_module_prefix,
                owned_modules=gateway_module_names(session, controller.id),
            )
            endpoint = endpoint_of(controller, controllers.CredentialRules.of(settings))
        except (NotEligibleError, ControllerError, ValueError) as exc:
            log.warning("job %s not sent: %s", job_id, exc)
            if job.state == "uploading":
                transfers.mark_upload_finished(session, job_id, False, str(exc), final=True)
            metrics.UPLOADS.labels(job.controller or "", "", "refused").inc()
            return "refused", None
        controller_id = controller.id
        cls = transport_class(controller.protocol)
        try:
            transfers.mark_upload_started(session, job_id, lease_s=settings.task_hard_time_limit_s)
        except InvalidTransitionError as exc:  # changed under us (cancelled, approved...)
            log.warning("job %s not sent: %s", job_id, exc)
            metrics.UPLOADS.labels(target.controller, target.protocol, "refused").inc()
            return "refused", None
    started = time.monotonic()

    def ended(result: str) -> str:
        metrics.STAGE_DURATION.labels("upload").observe(time.monotonic() - started)
        metrics.UPLOADS.labels(target.controller, target.protocol, result).inc()
        return result

    policy = RetryPolicy(
        max_attempts=settings.upload_retry_attempts,
        base_delay_s=settings.upload_backoff_base_s,
        max_delay_s=settings.upload_backoff_max_s,
        jitter=settings.upload_backoff_jitter,
    )

    def on_attempt(record: AttemptRecord) -> None:
        metrics.UPLOAD_ATTEMPTS.labels(target.controller, record.protocol).inc()
        if record.result != "ok":
            metrics.UPLOAD_FAILURES.labels(
                target.controller, record.protocol, record.error_kind or "unknown"
            ).inc()
        with sessions() as session:
            record_attempt(session, job_id, controller_id, record)

    try:
        outcome = upload_modules(
            lambda: cls(endpoint),
            target,
            modules,
            policy=policy,
            lock=controller_lock(settings, target.controller),
            on_attempt=on_attempt,
            sleep=sleep or time.sleep,
        )
    except paths.UnsafePathError as exc:
        with sessions() as session:
            transfers.mark_upload_finished(session, job_id, False, str(exc), final=True)
        return ended("refused"), None
    except Exception as exc:
        # A bug or an unmapped library error: never leave the job `uploading`. It goes back to
        # `ready` (or `failed` at the delivery cap) and the traceback is in the log.
        log.exception("upload of job %s crashed", job_id)
        with sessions() as session:
            job = transfers.mark_upload_finished(
                session, job_id, False, f"gateway error: {type(exc).__name__}: {exc}",
                max_attempts=settings.upload_max_attempts, dispatch=dispatch,
                retry_in_s=settings.requeue_countdown_s,
            )  # fmt: skip
        return ended("retry" if job.state == "ready" else "failed"), None
    with sessions() as session:
        if outcome.ok:
            row = controllers.get_by_name(session, target.controller)
            if row is not None:
                row.last_contact_at = dt.datetime.now(dt.UTC)
            transfers.mark_upload_finished(session, job_id, True, None)
            return ended("done"), outcome
        last = outcome.attempts[-1] if outcome.attempts else None
        transient = (
            last is not None
            and last.result == "failed"
            and outcome.error_kind
            in ("unreachable", "timeout", "connection_lost", "busy", "corrupted")
        )
        job = transfers.mark_upload_finished(
            session,
            job_id,
            False,
            outcome.error,
            final=not transient,
            max_attempts=settings.upload_max_attempts,
            dispatch=dispatch,
            retry_in_s=settings.requeue_countdown_s,
        )
        return ended("retry" if job.state == "ready" else "failed"), outcome
