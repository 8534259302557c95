"""Credentials come from env vars or a private secrets file the settings allow; errors name
where, never what."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from services.common.controllers import CredentialRuleError, CredentialRules
from services.robot_gateway.credentials import Credentials, CredentialsError, load_credentials

PREFIX = "ALIGNER_ROBOT_"


@pytest.fixture
def rules(tmp_path: Path) -> CredentialRules:
    directory = tmp_path / "robot-credentials"
    directory.mkdir()
    return CredentialRules(PREFIX, directory)


def secrets(rules: CredentialRules, doc: object, mode: int = 0o600, name: str = "cell.json") -> str:
    path = rules.directory / name
    path.write_text(json.dumps(doc))
    path.chmod(mode)
    return str(path)


def load(rules: CredentialRules, **kwargs: object) -> Credentials:
    fields: dict[str, object] = {
        "username_env": None, "password_env": None, "secrets_file": None, "environ": {}, **kwargs
    }  # fmt: skip
    return load_credentials(rules=rules, **fields)  # type: ignore[arg-type]


def test_env_vars_are_read_and_the_password_is_hidden(rules: CredentialRules) -> None:
    env = {f"{PREFIX}USER": "op", f"{PREFIX}PASSWORD": "pw-123"}
    creds = load(rules, username_env=f"{PREFIX}USER", password_env=f"{PREFIX}PASSWORD", environ=env)
    assert creds == Credentials("op", "pw-123")
    assert "pw-123" not in repr(creds)


def test_secrets_file_and_env_override(rules: CredentialRules) -> None:
    path = secrets(rules, {"username": "filer", "password": "from-file"})
    assert load(rules, secrets_file=path) == Credentials("filer", "from-file")
    # A name relative to the credentials directory is the same file.
    assert load(rules, secrets_file="cell.json") == Credentials("filer", "from-file")
    assert load(
        rules, password_env=f"{PREFIX}P", secrets_file=path, environ={f"{PREFIX}P": "env-pw"}
    ) == Credentials("filer", "env-pw")


def test_problems_name_the_variable_or_file_not_the_value(rules: CredentialRules) -> None:
    with pytest.raises(CredentialsError, match=f"{PREFIX}PW is not set"):
        load(rules, password_env=f"{PREFIX}PW")
    readable = secrets(rules, {"password": "leaky"}, mode=0o644)
    with pytest.raises(CredentialsError, match="readable by others") as info:
        load(rules, secrets_file=readable)
    assert "leaky" not in str(info.value)
    with pytest.raises(CredentialsError, match="cannot be read"):
        load(rules, secrets_file=str(rules.directory / "no.json"))
    not_json = rules.directory / "bad.json"
    not_json.write_text("password=x")
    not_json.chmod(0o600)
    with pytest.raises(CredentialsError, match="not JSON"):
        load(rules, secrets_file=str(not_json))


@pytest.mark.parametrize(
    ("field", "variable"),
    [
        ("password_env", "ALIGNER_WEBHOOK_SECRET"),
        ("password_env", "AWS_SECRET_ACCESS_KEY"),
        ("username_env", "HOME"),
        ("password_env", "aligner_robot_password"),  # names are case-sensitive
        ("password_env", "XALIGNER_ROBOT_PASSWORD"),
    ],
)
def test_variables_outside_the_prefix_are_refused_before_reading(
    rules: CredentialRules, field: str, variable: str
) -> None:
    with pytest.raises(CredentialsError, match=f"{field}: '{variable}' is refused.*{PREFIX}"):
        load(rules, **{field: variable}, environ={variable: "server-secret"})


def test_secrets_files_outside_the_directory_are_refused_links_and_dots_resolved(
    rules: CredentialRules, tmp_path: Path
) -> None:
    outside = tmp_path / "server-secret.json"
    outside.write_text(json.dumps({"password": "server-secret"}))
    outside.chmod(0o600)
    (rules.directory / "link.json").symlink_to(outside)
    (rules.directory / "sub").mkdir()
    (rules.directory / "dirlink").symlink_to(tmp_path)
    for named in (
        str(outside),
        "/etc/shadow",
        "../server-secret.json",
        str(rules.directory / ".." / "server-secret.json"),
        "sub/../../server-secret.json",
        "link.json",
        "dirlink/server-secret.json",
        str(rules.directory),
        ".",
    ):
        with pytest.raises(CredentialsError, match="must be inside") as info:
            load(rules, secrets_file=named)
        assert 'server-secret"' not in str(info.value), named
        with pytest.raises(CredentialRuleError, match=r"secrets_file: .* is refused"):
            rules.check(username_env=None, password_env=None, secrets_file=named)


def test_a_link_inside_the_directory_to_a_file_inside_is_followed(rules: CredentialRules) -> None:
    secrets(rules, {"username": "u", "password": "p"}, name="real.json")
    os.symlink(rules.directory / "real.json", rules.directory / "alias.json")
    assert load(rules, secrets_file="alias.json") == Credentials("u", "p")
