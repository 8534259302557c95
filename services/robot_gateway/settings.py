"""Settings of the robot gateway process (built once in ``services.robot_gateway.main``)."""

from __future__ import annotations

from pydantic import Field

from services.common.settings import BaseServiceSettings


class GatewaySettings(BaseServiceSettings):
    """``ALIGNER_*`` environment variables, like every service.

    Retries inside one task: ``upload_retry_attempts`` attempts with backoff
    ``base * 2**(n-1)`` capped at ``upload_backoff_max_s``, jittered. When they are used up on a
    transient error (controller busy, unreachable) the job goes back to ``ready`` and the task
    is sent again after ``requeue_countdown_s``, until ``upload_max_attempts`` (base settings)
    deliveries have failed.
    """

    concurrency: int = Field(default=4, ge=1)  # uploads in parallel (to different controllers)
    upload_retry_attempts: int = Field(default=3, ge=1)
    upload_backoff_base_s: float = Field(default=2.0, ge=0)
    upload_backoff_max_s: float = Field(default=30.0, ge=0)
    upload_backoff_jitter: float = Field(default=0.5, ge=0, le=1)
    requeue_countdown_s: float = Field(default=30.0, ge=0)
    # One upload at a time per controller: a Redis lock when a Redis URL is known (this, or
    # the broker's), else a file lock under data_dir (embedded, one machine).
    lock_redis_url: str | None = None
    lock_ttl_s: float = Field(default=900.0, gt=0)  # a crashed holder frees it after this
    lock_wait_s: float = Field(default=60.0, ge=0)
    # Before loading a job's module, the gateway unloads from the task the modules it loaded
    # there for earlier jobs (each has a global PROC main: two would clash). Only names with
    # this prefix (the RAPID writer's TRIM_<job>) that are also in its upload records, and
    # their parts; "" = never unload anything.
    owned_module_prefix: str = Field(default="TRIM_", pattern=r"^([A-Za-z][A-Za-z0-9_]*)?$")

    @property
    def redis_lock_url(self) -> str | None:
        if self.lock_redis_url:
            return self.lock_redis_url
        if self.broker.startswith(("redis://", "rediss://")):
            return self.broker
        return None


def gateway_settings_from(settings: BaseServiceSettings) -> GatewaySettings:
    """GatewaySettings sharing the database, broker and data dir of another service's
    settings (the embedded ``aligner serve`` runs the gateway inside the worker)."""
    if isinstance(settings, GatewaySettings):
        return settings
    shared = {name: getattr(settings, name) for name in BaseServiceSettings.model_fields}
    return GatewaySettings(**shared)
