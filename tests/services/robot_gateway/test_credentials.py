"""Credentials come from env vars or a private secrets file; errors name where, never what."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.robot_gateway.credentials import Credentials, CredentialsError, load_credentials


def secrets(tmp_path: Path, doc: object, mode: int = 0o600) -> str:
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(doc))
    path.chmod(mode)
    return str(path)


def test_env_vars_are_read_and_the_password_is_hidden(tmp_path: Path) -> None:
    creds = load_credentials(
        username_env="U", password_env="P", secrets_file=None, environ={"U": "op", "P": "pw-123"}
    )
    assert creds == Credentials("op", "pw-123")
    assert "pw-123" not in repr(creds)


def test_secrets_file_and_env_override(tmp_path: Path) -> None:
    path = secrets(tmp_path, {"username": "filer", "password": "from-file"})
    assert load_credentials(
        username_env=None, password_env=None, secrets_file=path, environ={}
    ) == Credentials("filer", "from-file")
    assert load_credentials(
        username_env=None, password_env="P", secrets_file=path, environ={"P": "env-pw"}
    ) == Credentials("filer", "env-pw")


def test_problems_name_the_variable_or_file_not_the_value(tmp_path: Path) -> None:
    with pytest.raises(CredentialsError, match="ROBOT_PW is not set"):
        load_credentials(username_env=None, password_env="ROBOT_PW", secrets_file=None, environ={})
    readable = secrets(tmp_path, {"password": "leaky"}, mode=0o644)
    with pytest.raises(CredentialsError, match="readable by others") as info:
        load_credentials(username_env=None, password_env=None, secrets_file=readable, environ={})
    assert "leaky" not in str(info.value)
    with pytest.raises(CredentialsError, match="cannot be read"):
        load_credentials(
            username_env=None, password_env=None, secrets_file=str(tmp_path / "no.json"), environ={}
        )
    not_json = tmp_path / "bad.json"
    not_json.write_text("password=x")
    not_json.chmod(0o600)
    with pytest.raises(CredentialsError, match="not JSON"):
        load_credentials(
            username_env=None, password_env=None, secrets_file=str(not_json), environ={}
        )
