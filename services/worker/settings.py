"""Settings of the worker process (built once in services.worker.main)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.common.settings import BaseServiceSettings


class WorkerSettings(BaseServiceSettings):
    concurrency: int = Field(default=1, ge=1)
    queues: str = "compute"  # comma-separated; the embedded `aligner serve` adds `upload`
    # Seconds between database progress writes during registration (the z-layer search
    # reports many small steps); the first comes one interval after the start.
    progress_interval_s: float = Field(default=0.5, ge=0)
    # Niceness of the task processes: registrations are batch work that may wait a few
    # milliseconds, the API's answers to the MES and the robot uploads on the same machine
    # should not (0 leaves the priority unchanged).
    cpu_nice: int = Field(default=10, ge=0, le=19)
    # Written (with the worker's pid) once the worker consumes its queues: `aligner serve`
    # opens the API only then, so the first job after start does not wait for the worker.
    ready_file: Path | None = None
