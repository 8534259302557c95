"""Controller credentials: from environment variables or a secrets file the record names.

The database stores only where the credentials are (variable names, a file path), never the
values. Values are returned as :class:`Credentials`, whose ``repr`` hides the password; nothing
here logs them. Only the variables and the directory the settings allow are read
(:class:`services.common.controllers.CredentialRules`), whatever a record names.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field

from services.common.controllers import CredentialRuleError, CredentialRules


class CredentialsError(ValueError):
    """The record points at credentials that are not there (names the variable or file)."""


@dataclass(frozen=True)
class Credentials:
    username: str = ""
    password: str = field(default="", repr=False)


def load_credentials(
    *,
    username_env: str | None,
    password_env: str | None,
    secrets_file: str | None,
    rules: CredentialRules,
    environ: Mapping[str, str] | None = None,
) -> Credentials:
    """Environment variables win over the file for the fields they name.

    The secrets file is JSON ``{"username": "...", "password": "..."}``; it must not be
    readable by group or others (like an SSH key). Raises CredentialsError, also when the
    record names a variable or file ``rules`` forbid.
    """
    env = os.environ if environ is None else environ
    try:
        path = rules.check(
            username_env=username_env, password_env=password_env, secrets_file=secrets_file
        )
    except CredentialRuleError as exc:
        raise CredentialsError(str(exc)) from exc
    username = password = ""
    if path is not None:
        try:
            # The resolved path, opened without following a link swapped in since.
            with os.fdopen(os.open(path, os.O_RDONLY | os.O_NOFOLLOW), encoding="utf-8") as f:
                mode = os.fstat(f.fileno()).st_mode
                raw = f.read()
        except OSError as exc:
            raise CredentialsError(f"secrets file {path} cannot be read: {exc.strerror}") from exc
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise CredentialsError(f"secrets file {path} is readable by others; chmod 600 it")
        try:
            doc = json.loads(raw)
        except ValueError as exc:
            raise CredentialsError(f"secrets file {path} is not JSON") from exc
        if not isinstance(doc, dict):
            raise CredentialsError(f"secrets file {path} must hold a JSON object")
        username = str(doc.get("username", ""))
        password = str(doc.get("password", ""))
    for var, is_password in ((username_env, False), (password_env, True)):
        if not var:
            continue
        if var not in env:
            raise CredentialsError(f"environment variable {var} is not set")
        if is_password:
            password = env[var]
        else:
            username = env[var]
    return Credentials(username=username, password=password)
