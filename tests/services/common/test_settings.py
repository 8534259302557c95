from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.common.settings import BaseServiceSettings


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The default data_dir is ./data: keep what the settings make there out of the checkout.
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ALIGNER_DATA_DIR", raising=False)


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
    # The key that seals the per-key webhook secrets follows the same policy.
    monkeypatch.delenv("ALIGNER_WEBHOOK_SECRETS_KEY", raising=False)
    with pytest.raises(ValidationError, match="ALIGNER_WEBHOOK_SECRETS_KEY"):
        BaseServiceSettings(mode="production", webhook_secret="s3cr3t")
    ok = BaseServiceSettings(
        mode="production", webhook_secret="s3cr3t-from-vault", webhook_secrets_key="k-from-vault"
    )
    assert ok.webhook_secret is not None


def test_hard_time_limit_must_exceed_the_soft_one() -> None:
    with pytest.raises(ValidationError, match="hard"):
        BaseServiceSettings(task_soft_time_limit_s=100, task_hard_time_limit_s=100)


def test_the_artifact_store_is_local_by_default_and_s3_by_url(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from services.common.storage import LocalArtifactStore, S3ArtifactStore, open_store

    monkeypatch.delenv("ALIGNER_ARTIFACT_STORE", raising=False)
    assert isinstance(open_store(BaseServiceSettings(data_dir=tmp_path)), LocalArtifactStore)
    monkeypatch.setenv("ALIGNER_ARTIFACT_STORE", "s3://aligner-artifacts/factory-1/")
    monkeypatch.setenv("ALIGNER_S3_ENDPOINT_URL", "http://minio:9000")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    store = open_store(BaseServiceSettings(data_dir=tmp_path))
    assert isinstance(store, S3ArtifactStore)
    assert (store.bucket, store.prefix) == ("aligner-artifacts", "factory-1/")
    assert store.client.meta.endpoint_url == "http://minio:9000"
    assert store.object_key("ab" * 32) == f"factory-1/ab/ab/{'ab' * 32}"


@pytest.mark.parametrize(
    "url",
    ["s3://", "s3://Bad_Bucket/x", "https://bucket/x", "s3://bucket/x?versionId=1", "bucket"],
)
def test_an_unusable_artifact_store_url_is_refused_naming_the_variable(url: str) -> None:
    with pytest.raises(
        ValidationError, match=r"ALIGNER_ARTIFACT_STORE: .* is not s3://BUCKET|no query"
    ):
        BaseServiceSettings(artifact_store=url)


def test_the_data_dir_and_its_sqlite_files_are_the_service_users_only(tmp_path: Path) -> None:
    from sqlalchemy import text

    from services.common.db import make_engine

    data_dir = tmp_path / "data"
    data_dir.mkdir(mode=0o755)
    old_db = data_dir / "aligner.db"
    old_db.touch(mode=0o644)  # made by an older version: world-readable
    old_db.chmod(0o644)
    previous = os.umask(0o022)
    try:
        settings = BaseServiceSettings(data_dir=data_dir)
        settings.ensure_dirs()
        engine = make_engine(settings.db_url)
        with engine.begin() as conn:  # SQLite writes the file and its journal
            conn.execute(text("CREATE TABLE t (x INTEGER)"))
            conn.execute(text("INSERT INTO t VALUES (1)"))
        engine.dispose()
    finally:
        os.umask(previous)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in data_dir.iterdir() if p.is_file()}
    assert modes == {"aligner.db": 0o600, "broker.db": 0o600}
    assert stat.S_IMODE(data_dir.stat().st_mode) == 0o700
    assert stat.S_IMODE((data_dir / "artifacts").stat().st_mode) == 0o700
    assert stat.S_IMODE((data_dir / "secrets" / "webhook").stat().st_mode) == 0o600


def test_a_credential_prefix_covering_the_services_own_settings_is_refused() -> None:
    for prefix in ("ALIGNER_", "ALIGNER_W", "ALIGNER_SESSION", "A"):
        with pytest.raises(ValidationError, match="ALIGNER_CREDENTIAL_ENV_PREFIX"):
            BaseServiceSettings(credential_env_prefix=prefix)
    assert BaseServiceSettings(credential_env_prefix="CELL_").credential_env_prefix == "CELL_"
