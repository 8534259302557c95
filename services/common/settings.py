"""Settings shared by every service process (API, worker, robot gateway).

One pydantic-settings class per service subclasses :class:`BaseServiceSettings`; each entry
point builds its class once and passes it down. Environment variables use the prefix
``ALIGNER_`` (``ALIGNER_DATA_DIR``, ``ALIGNER_DATABASE_URL``, ``ALIGNER_BROKER_URL``, ...).

With only ``data_dir`` set the service runs embedded: the database is a SQLite file and the
Celery broker is kombu's SQLAlchemy transport on another SQLite file, both under ``data_dir``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# Dev-only secret; production mode refuses to start with it (or with none).
DEV_WEBHOOK_SECRET = "dev-webhook-secret-change-me"


class SettingsError(ValueError):
    """The settings cannot be used (e.g. a default secret in production mode)."""


def secret_or_dev_default(
    value: SecretStr | None, *, mode: str, dev_default: str, variable: str
) -> SecretStr:
    """``value``; in dev mode a missing one becomes ``dev_default``. Production mode refuses a
    missing or default secret (SettingsError naming ``variable``)."""
    if value is None and mode == "dev":
        return SecretStr(dev_default)
    if mode == "production":
        plain = value.get_secret_value() if value else ""
        if not plain or plain == dev_default:
            raise SettingsError(f"{variable} must be set to a non-default value in production mode")
    assert value is not None
    return value


LogFormat = Literal["json", "console"]


class LogSettings(BaseSettings):
    """How a process logs (services.common.logs): every service, and the CLI."""

    model_config = SettingsConfigDict(env_prefix="ALIGNER_", extra="ignore")

    mode: Literal["dev", "production"] = "dev"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    # None: JSON lines in production mode (a log shipper reads them), human lines in dev.
    log_format: LogFormat | None = None

    @property
    def log_renderer(self) -> LogFormat:
        if self.log_format is not None:
            return self.log_format
        return "json" if self.mode == "production" else "console"


class BaseServiceSettings(LogSettings):
    data_dir: Path = Path("./data")
    # None means "embedded default under data_dir"; filled in by the validator below.
    database_url: str | None = None
    broker_url: str | None = None
    artifact_dir: Path | None = None
    # Where artifacts live when several hosts share them: ``s3://bucket/prefix`` (an
    # S3-compatible server; credentials from the standard AWS variables or a profile, never
    # here). None: the local ``artifact_dir``.
    artifact_store: str | None = None
    s3_endpoint_url: str | None = None  # MinIO / Ceph / another S3-compatible server
    s3_region: str | None = None

    # Signing key for webhook bodies (HMAC-SHA256). No default in production.
    webhook_secret: SecretStr | None = None
    webhook_timeout_s: float = Field(default=5.0, gt=0)
    webhook_max_attempts: int = Field(default=6, ge=1)
    webhook_backoff_s: float = Field(default=2.0, gt=0)  # delay n = backoff * 4**(n-1)

    # Worker/task limits (shared: the broker's visibility timeout must exceed the hard limit).
    task_soft_time_limit_s: int = Field(default=600, gt=0)
    task_hard_time_limit_s: int = Field(default=660, gt=0)
    job_max_attempts: int = Field(default=3, ge=1)  # deliveries of one stage before `failed`
    upload_max_attempts: int = Field(default=5, ge=1)
    # A running stage refreshes its lease every lease/3 s; a stage whose lease expired (its
    # worker died) may be taken over by a redelivered or re-enqueued task.
    job_lease_s: float = Field(default=60.0, gt=0)
    # Jobs still `queued` this long after their last enqueue are enqueued again (the broker may
    # have lost the message, e.g. a Redis restart without persistence).
    requeue_after_s: float = Field(default=300.0, gt=0)
    sweep_interval_s: float = Field(default=2.0, gt=0)
    # Workers write a heartbeat this often; /readyz wants one younger than heartbeat_max_age_s
    # for each queue.
    heartbeat_interval_s: float = Field(default=2.0, gt=0)
    heartbeat_max_age_s: float = Field(default=10.0, gt=0)
    # The embedded broker (kombu's SQLAlchemy transport) is polled: seconds between polls of an
    # idle queue. Each poll costs a consuming process about 2.5 ms of CPU (at 0.05 s: ~5 % of
    # a core while idle); each stage of a job waits half of it on average. kombu's default, 1 s.
    broker_poll_interval_s: float = Field(default=0.05, gt=0)
    # The compute worker and the gateway have no API: with a port set, each one's main process
    # serves its host's metrics at http://metrics_host:metrics_port/metrics (unauthenticated:
    # keep it on the service network). The API serves /metrics itself.
    metrics_host: str = "127.0.0.1"
    metrics_port: int | None = Field(default=None, ge=1, le=65535)

    @model_validator(mode="after")
    def _fill_embedded_defaults(self) -> BaseServiceSettings:
        data_dir = self.data_dir.expanduser().resolve()
        self.data_dir = data_dir
        if self.database_url is None:
            self.database_url = f"sqlite:///{data_dir / 'aligner.db'}"
        if self.broker_url is None:
            self.broker_url = f"sqla+sqlite:///{data_dir / 'broker.db'}"
        if self.artifact_dir is None:
            self.artifact_dir = data_dir / "artifacts"
        if self.artifact_store is not None:
            from services.common.storage import parse_store_url

            try:
                parse_store_url(self.artifact_store)
            except ValueError as exc:
                raise SettingsError(f"ALIGNER_ARTIFACT_STORE: {exc}") from None
        self.webhook_secret = secret_or_dev_default(
            self.webhook_secret,
            mode=self.mode,
            dev_default=DEV_WEBHOOK_SECRET,
            variable="ALIGNER_WEBHOOK_SECRET",
        )
        if self.task_hard_time_limit_s <= self.task_soft_time_limit_s:
            raise SettingsError("task_hard_time_limit_s must be greater than the soft limit")
        return self

    @property
    def db_url(self) -> str:
        assert self.database_url is not None
        return self.database_url

    @property
    def broker(self) -> str:
        assert self.broker_url is not None
        return self.broker_url

    @property
    def artifacts_path(self) -> Path:
        assert self.artifact_dir is not None
        return self.artifact_dir

    @property
    def is_embedded_broker(self) -> bool:
        return self.broker.startswith("sqla+")

    def ensure_dirs(self) -> None:
        """Create data_dir (embedded SQLite files live there) and the local artifact_dir
        unless the artifacts live in S3."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        if self.artifact_store is None:
            self.artifacts_path.mkdir(parents=True, exist_ok=True)
