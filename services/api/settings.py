"""Settings of the API process (built once at its entry point and passed to create_app)."""

from __future__ import annotations

from pydantic import Field

from services.common.settings import BaseServiceSettings


class ApiSettings(BaseServiceSettings):
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    # Largest accepted model or curve file (HTTP 413 above it).
    max_upload_bytes: int = Field(default=100 * 1024 * 1024, gt=0)
    # Run the webhook/requeue sweep thread in this process (see services.common.sweeper).
    run_sweeper: bool = True
    default_page_size: int = Field(default=50, ge=1, le=500)
