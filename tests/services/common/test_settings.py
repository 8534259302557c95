from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from services.common.settings import BaseServiceSettings


def test_only_data_dir_gives_the_embedded_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for var in ("ALIGNER_DATABASE_URL", "ALIGNER_BROKER_URL", "ALIGNER_ARTIFACT_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("ALIGNER_DATA_DIR", str(tmp_path))
    settings = BaseServiceSettings()
    assert settings.db_url == f"sqlite:///{tmp_path / 'aligner.db'}"
    assert settings.broker == f"sqla+sqlite:///{tmp_path / 'broker.db'}"
    assert settings.artifacts_path == tmp_path / "artifacts"
    assert settings.is_embedded_broker


def test_environment_switches_to_postgres_and_redis(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ALIGNER_DATABASE_URL", "postgresql+psycopg://u@db/aligner")
    monkeypatch.setenv("ALIGNER_BROKER_URL", "redis://redis:6379/0")
    settings = BaseServiceSettings()
    assert settings.db_url.startswith("postgresql+psycopg://")
    assert settings.broker == "redis://redis:6379/0" and not settings.is_embedded_broker


def test_production_refuses_the_default_or_a_missing_secret(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("ALIGNER_WEBHOOK_SECRET", raising=False)
    with pytest.raises(ValidationError, match="ALIGNER_WEBHOOK_SECRET"):
        BaseServiceSettings(mode="production")
    with pytest.raises(ValidationError, match="ALIGNER_WEBHOOK_SECRET"):
        BaseServiceSettings(mode="production", webhook_secret="dev-webhook-secret-change-me")
    ok = BaseServiceSettings(mode="production", webhook_secret="s3cr3t-from-vault")
    assert ok.webhook_secret is not None


def test_hard_time_limit_must_exceed_the_soft_one() -> None:
    with pytest.raises(ValidationError, match="hard"):
        BaseServiceSettings(task_soft_time_limit_s=100, task_hard_time_limit_s=100)
