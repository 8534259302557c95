"""Controller records, in one place: the request schema an admin fills in (API body,
``aligner controllers add``), create/read, and the connection test's request and result.

The test itself runs on the gateway (only the gateway host reaches the cell network and
holds robot credentials): the API or the dashboard asks for it (:func:`request_check`
commits ``pending`` and sends ``robot_gateway.check_controller``), the gateway stores what it
found (:func:`record_check`), and both read it from the row.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from sqlalchemy import select
from sqlalchemy.orm import Session

from services.common import paths
from services.common.models import Controller, utcnow
from services.common.settings import BaseServiceSettings
from services.jobs import messages

PROTOCOLS = ("ftp", "ftps", "sftp", "rws1", "rws2")  # ftps: explicit FTPS (FTP transport)
DEFAULT_REMOTE_DIRS = {
    "ftp": "/HOME/trim",
    "ftps": "/HOME/trim",
    "sftp": "/HOME/trim",
    "rws1": "$home/trim",
    "rws2": "$home/trim",
}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")
_HOST = re.compile(r"[A-Za-z0-9_.:\[\]-]{1,255}\Z")
_ENV_VAR = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,127}\Z")


class ControllerError(ValueError):
    """A controller request that cannot be done (unknown name, duplicate, bad record)."""


class CredentialRuleError(ControllerError):
    """A record names credentials where the settings do not allow them (names the rule)."""


@dataclass(frozen=True)
class CredentialRules:
    """Where controller credentials may come from: environment variables whose names start
    with ``env_prefix``, files inside ``directory``. Checked when an admin registers a record
    and again each time the gateway reads the credentials (the file system may have changed)."""

    env_prefix: str
    directory: Path

    @classmethod
    def of(cls, settings: BaseServiceSettings) -> CredentialRules:
        return cls(settings.credential_env_prefix, settings.credentials_path)

    def check(
        self, *, username_env: str | None, password_env: str | None, secrets_file: str | None
    ) -> Path | None:
        """The secrets file resolved (links and '..' followed), or None when the record names
        none. Raises CredentialRuleError naming the field and the rule."""
        for field, variable in (("username_env", username_env), ("password_env", password_env)):
            if variable and not variable.startswith(self.env_prefix):
                raise CredentialRuleError(
                    f"{field}: {variable!r} is refused: credential variables must start with "
                    f"{self.env_prefix!r} (setting ALIGNER_CREDENTIAL_ENV_PREFIX)"
                )
        if not secrets_file:
            return None
        root = self.directory.resolve()
        resolved = (root / secrets_file).resolve()  # an absolute secrets_file stays itself
        if resolved == root or not resolved.is_relative_to(root):
            raise CredentialRuleError(
                f"secrets_file: {secrets_file!r} is refused: secrets files must be inside "
                f"{root}, links and '..' resolved (setting ALIGNER_CREDENTIAL_DIR)"
            )
        return resolved


class ControllerSpec(BaseModel):
    """A controller record as an admin gives it (API body, ``aligner controllers add``)."""

    model_config = ConfigDict(extra="forbid")

    name: str
    protocol: Literal["ftp", "ftps", "sftp", "rws1", "rws2"]
    host: str
    port: int = Field(ge=1, le=65535)
    remote_dir: str | None = None  # default per protocol
    rapid_task: str = "T_ROB1"
    load_after_upload: bool | None = None  # default: True for RWS, False for FTP/SFTP
    tls_verify: Literal["verify", "insecure", "pinned"] = "verify"
    tls_fingerprint_sha256: str | None = None
    username_env: str | None = None
    password_env: str | None = None
    secrets_file: str | None = None
    connect_timeout_s: float = Field(default=5.0, gt=0, le=120)
    io_timeout_s: float = Field(default=30.0, gt=0, le=600)

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        if not _NAME.match(value):
            raise ValueError("name: letters, digits, '.', '_' or '-', at most 64")
        return value

    @field_validator("host")
    @classmethod
    def _host(cls, value: str) -> str:
        if not _HOST.match(value):
            raise ValueError("host: a host name or IP address")
        return value

    @field_validator("rapid_task")
    @classmethod
    def _task(cls, value: str) -> str:
        try:
            return paths.check_rapid_identifier(value, what="RAPID task")
        except paths.UnsafePathError as exc:
            raise ValueError(str(exc)) from exc

    @field_validator("username_env", "password_env")
    @classmethod
    def _env(cls, value: str | None) -> str | None:
        if value is not None and not _ENV_VAR.match(value):
            raise ValueError(f"{value!r} is not an environment variable name")
        return value

    @field_validator("tls_fingerprint_sha256")
    @classmethod
    def _fingerprint(cls, value: str | None) -> str | None:
        if value is None:
            return None
        hex_digits = value.replace(":", "").strip().lower()
        if not re.fullmatch(r"[0-9a-f]{64}", hex_digits):
            raise ValueError("tls_fingerprint_sha256: 64 hex digits (SHA-256), ':' allowed")
        return hex_digits

    @model_validator(mode="after")
    def _defaults(self) -> ControllerSpec:
        if self.remote_dir is None:
            self.remote_dir = DEFAULT_REMOTE_DIRS[self.protocol]
        try:
            self.remote_dir = paths.check_remote_dir(self.remote_dir)
        except paths.UnsafePathError as exc:
            raise ValueError(str(exc)) from exc
        if self.load_after_upload is None:
            self.load_after_upload = self.protocol in ("rws1", "rws2")
        if self.load_after_upload and self.protocol not in ("rws1", "rws2"):
            raise ValueError(f"{self.protocol} cannot load modules; use --no-load")
        if self.tls_verify == "pinned" and not self.tls_fingerprint_sha256:
            raise ValueError("tls_verify 'pinned' needs tls_fingerprint_sha256")
        if self.tls_fingerprint_sha256 and self.tls_verify != "pinned":
            self.tls_verify = "pinned"
        return self


def get_by_name(session: Session, name: str) -> Controller | None:
    return session.scalars(select(Controller).where(Controller.name == name)).first()


def all_controllers(session: Session) -> list[Controller]:
    return list(session.scalars(select(Controller).order_by(Controller.name)))


def require_controller(session: Session, name: str) -> Controller:
    row = get_by_name(session, name)
    if row is None:
        raise ControllerError(f"no controller named {name!r}")
    return row


def add_controller(session: Session, spec: ControllerSpec, rules: CredentialRules) -> Controller:
    """Raises CredentialRuleError when the credentials are named where ``rules`` forbid,
    ControllerError when the name is taken."""
    rules.check(
        username_env=spec.username_env,
        password_env=spec.password_env,
        secrets_file=spec.secrets_file,
    )
    if get_by_name(session, spec.name) is not None:
        raise ControllerError(f"controller {spec.name!r} exists already")
    row = Controller(**spec.model_dump())
    session.add(row)
    session.commit()
    return row


# --- the connection test ------------------------------------------------------------------

CHECK_STATES = ("pending", "ok", "failed")


def request_check(session: Session, name: str, *, dispatch: messages.Dispatch) -> Controller:
    """Ask the gateway to test the controller: ``pending`` now, its result on the row later.
    Raises ControllerError for an unknown name."""
    row = require_controller(session, name)
    row.check_state = "pending"
    row.check_requested_at = utcnow()
    session.commit()
    messages.send_controller_check(dispatch, row.name)
    return row


def record_check(session: Session, name: str, *, ok: bool, result: dict[str, Any]) -> Controller:
    """Store what the gateway's test found (``result``: JSON, never a credential)."""
    row = require_controller(session, name)
    now = utcnow()
    row.check_state = "ok" if ok else "failed"
    row.checked_at = now
    row.check_result = result
    if ok:
        row.last_contact_at = now
    session.commit()
    return row
