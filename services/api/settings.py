"""Settings of the API process (built once at its entry point and passed to create_app)."""

from __future__ import annotations

from pydantic import Field, SecretStr, model_validator

from services.common.settings import (
    DEV_WEBHOOK_SECRET,
    BaseServiceSettings,
    SettingsError,
    is_loopback,
    resolve_secret,
)

# A published development key of the dashboard's session cookies (see DEV_WEBHOOK_SECRET):
# with it anyone could forge an admin session. Never a default.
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
    # Signs the dashboard's session cookies and CSRF tokens (ALIGNER_SESSION_SECRET); unset
    # in dev mode: a random one kept in data_dir/secrets/session.
    session_secret: SecretStr | None = None
    # Failed dashboard sign-ins allowed per client address and per key id within the window;
    # then 429 with Retry-After. Counted in Redis (login_limit_storage_url, else the broker's
    # when it is Redis: shared by every API process), else in each process's memory.
    login_failures_per_address: int = Field(default=10, ge=1)
    login_failures_per_key: int = Field(default=5, ge=1)
    login_failure_window_s: int = Field(default=300, ge=1)
    login_limit_storage_url: str | None = None
    # `aligner serve` restarts a worker that died after supervisor_backoff_s, doubling while
    # it keeps dying young, at most supervisor_backoff_max_s; and restarts a compute worker
    # that ran nothing for stall_after_s while jobs waited.
    supervisor_backoff_s: float = Field(default=1.0, gt=0)
    supervisor_backoff_max_s: float = Field(default=30.0, gt=0)
    stall_after_s: float = Field(default=30.0, gt=0)

    @property
    def login_limit_storage(self) -> str:
        if self.login_limit_storage_url:
            return self.login_limit_storage_url
        if self.broker.startswith(("redis://", "rediss://")):
            return self.broker
        return "memory://"

    @model_validator(mode="after")
    def _session_secret_policy(self) -> ApiSettings:
        self.session_secret = resolve_secret(
            self.session_secret,
            mode=self.mode,
            variable="ALIGNER_SESSION_SECRET",
            published=DEV_SESSION_SECRET,
            data_dir=self.data_dir,
            file_name="session",
        )
        if not is_loopback(self.host):
            for variable, value, published in (
                ("ALIGNER_SESSION_SECRET", self.session_secret, DEV_SESSION_SECRET),
                ("ALIGNER_WEBHOOK_SECRET", self.webhook_secret, DEV_WEBHOOK_SECRET),
            ):
                if value is not None and value.get_secret_value() == published:
                    raise SettingsError(
                        f"{variable} is the published development secret; refused while "
                        f"listening on {self.host} (beyond loopback)"
                    )
        return self
