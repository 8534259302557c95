"""Settings of the worker process (built once in services.worker.main)."""

from __future__ import annotations

from pydantic import Field

from services.common.settings import BaseServiceSettings


class WorkerSettings(BaseServiceSettings):
    concurrency: int = Field(default=1, ge=1)
    queues: str = "compute"  # comma-separated; the embedded `aligner serve` adds `upload`
    # Seconds between database progress writes during registration (the z-layer search
    # reports many small steps).
    progress_interval_s: float = Field(default=0.5, ge=0)
