"""ApiSettings: the dashboard's session key follows the same policy as the webhook secret."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.api.settings import DEV_SESSION_SECRET, ApiSettings


def test_dev_mode_gets_a_dev_session_key(tmp_path) -> None:
    settings = ApiSettings(data_dir=tmp_path)
    assert settings.session_secret is not None
    assert settings.session_secret.get_secret_value() == DEV_SESSION_SECRET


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
