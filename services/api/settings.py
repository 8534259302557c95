"""Settings of the API process (built once at its entry point and passed to create_app)."""

from __future__ import annotations

from pydantic import Field, SecretStr, model_validator

from services.common.settings import BaseServiceSettings, secret_or_dev_default

# Dev-only key for the dashboard's session cookies; production mode refuses it (or none).
DEV_SESSION_SECRET = "dev-session-secret-change-me"


class ApiSettings(BaseServiceSettings):
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    # Largest accepted model or curve file (HTTP 413 above it).
    max_upload_bytes: int = Field(default=100 * 1024 * 1024, gt=0)
    # Run the webhook/requeue sweep thread in this process (see services.jobs.sweep).
    run_sweeper: bool = True
    default_page_size: int = Field(default=50, ge=1, le=500)
    # Database connections kept per API process, and extra ones allowed under bursts. A
    # request holds one only while it reads or writes (never while an upload streams in).
    db_pool_size: int = Field(default=10, ge=1)
    db_max_overflow: int = Field(default=10, ge=0)
    # Signs the dashboard's session cookies and CSRF tokens (ALIGNER_SESSION_SECRET).
    session_secret: SecretStr | None = None
    # `aligner serve` restarts a worker that died after supervisor_backoff_s, doubling while
    # it keeps dying young, at most supervisor_backoff_max_s; and restarts a compute worker
    # that ran nothing for stall_after_s while jobs waited.
    supervisor_backoff_s: float = Field(default=1.0, gt=0)
    supervisor_backoff_max_s: float = Field(default=30.0, gt=0)
    stall_after_s: float = Field(default=30.0, gt=0)

    @model_validator(mode="after")
    def _session_secret_policy(self) -> ApiSettings:
        self.session_secret = secret_or_dev_default(
            self.session_secret,
            mode=self.mode,
            dev_default=DEV_SESSION_SECRET,
            variable="ALIGNER_SESSION_SECRET",
        )
        return self
