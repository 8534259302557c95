"""ApiSettings: the dashboard's session key follows the same policy as the webhook secret."""

from __future__ import annotations

import logging
import stat
import threading
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.api.settings import DEV_SESSION_SECRET, ApiSettings
from services.common.settings import DEV_WEBHOOK_SECRET, data_dir_secret


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_dev_mode_keeps_a_random_secret_per_data_dir_across_restarts(tmp_path: Path) -> None:
    first = ApiSettings(data_dir=tmp_path / "a")
    assert first.session_secret is not None and first.webhook_secret is not None
    session_key = first.session_secret.get_secret_value()
    assert session_key not in (DEV_SESSION_SECRET, first.webhook_secret.get_secret_value())
    assert len(session_key) >= 43  # 32 random bytes
    secret_file = tmp_path / "a" / "secrets" / "session"
    assert secret_file.read_text().strip() == session_key
    assert _mode(secret_file) == 0o600 and _mode(secret_file.parent) == 0o700
    restarted = ApiSettings(data_dir=tmp_path / "a")
    assert restarted.session_secret == first.session_secret
    assert restarted.webhook_secret == first.webhook_secret
    other = ApiSettings(data_dir=tmp_path / "b")
    assert other.session_secret != first.session_secret
    assert restarted.webhook_secrets_key == first.webhook_secrets_key
    names = sorted(p.name for p in secret_file.parent.iterdir())
    assert names == ["session", "webhook", "webhook-secrets-key"]  # nothing half-written left


def test_processes_starting_at_once_share_one_secret(tmp_path: Path) -> None:
    found: list[str] = []
    threads = [
        threading.Thread(
            target=lambda: found.append(data_dir_secret(tmp_path, "race").get_secret_value())
        )
        for _ in range(8)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(found) == 8 and len(set(found)) == 1


def test_a_secret_file_readable_by_others_or_empty_is_refused(tmp_path: Path) -> None:
    ApiSettings(data_dir=tmp_path)
    secret_file = tmp_path / "secrets" / "session"
    secret_file.chmod(0o644)
    with pytest.raises(ValidationError, match="readable by others; chmod 600"):
        ApiSettings(data_dir=tmp_path)
    secret_file.chmod(0o600)
    secret_file.write_text("\n")
    with pytest.raises(ValidationError, match="holds no secret"):
        ApiSettings(data_dir=tmp_path)


@pytest.mark.parametrize(
    ("variable", "field", "published"),
    [
        ("ALIGNER_SESSION_SECRET", "session_secret", DEV_SESSION_SECRET),
        ("ALIGNER_WEBHOOK_SECRET", "webhook_secret", DEV_WEBHOOK_SECRET),
    ],
)
def test_the_published_dev_secrets_are_refused_beyond_loopback_and_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, variable: str, field: str, published: str
) -> None:
    for host in ("0.0.0.0", "192.168.10.5", "::", "aligner.factory.lan"):
        with pytest.raises(ValidationError, match=f"{variable} is the published .* {host}"):
            ApiSettings(data_dir=tmp_path, host=host, **{field: published})
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        for host in ("127.0.0.1", "::1", "localhost"):
            ApiSettings(data_dir=tmp_path, host=host, **{field: published})
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3 and all(f"{variable} is the published" in w for w in warnings)
    # The generated secret is fine on any address.
    assert ApiSettings(data_dir=tmp_path, host="0.0.0.0").session_secret is not None


@pytest.mark.parametrize("session_secret", [None, DEV_SESSION_SECRET])
def test_production_refuses_a_missing_or_default_session_key(tmp_path, session_secret) -> None:
    with pytest.raises(ValidationError, match="ALIGNER_SESSION_SECRET"):
        ApiSettings(
            data_dir=tmp_path,
            mode="production",
            webhook_secret="from-the-vault",
            webhook_secrets_key="from-the-vault-too",
            session_secret=session_secret,
        )


def test_production_accepts_a_real_session_key(tmp_path) -> None:
    settings = ApiSettings(
        data_dir=tmp_path,
        mode="production",
        webhook_secret="w",
        webhook_secrets_key="k",
        session_secret="s-from-vault",
    )
    assert settings.session_secret is not None
    assert settings.session_secret.get_secret_value() == "s-from-vault"
