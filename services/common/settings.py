"""Settings shared by every service process (API, worker, robot gateway).

One pydantic-settings class per service subclasses :class:`BaseServiceSettings`; each entry
point builds its class once and passes it down. Environment variables use the prefix
``ALIGNER_`` (``ALIGNER_DATA_DIR``, ``ALIGNER_DATABASE_URL``, ``ALIGNER_BROKER_URL``, ...).

With only ``data_dir`` set the service runs embedded: the database is a SQLite file and the
Celery broker is kombu's SQLAlchemy transport on another SQLite file, both under ``data_dir``.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import secrets
import stat
import tempfile
from functools import cached_property
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from aligner_engine.io import InputLimits
from services.common.egress import CallbackPolicy
from services.common.secretbox import SecretBox
from services.common.storage import S3_CACHE_MAX_BYTES

log = logging.getLogger(__name__)

# A development secret once published in these docs and examples: anyone can sign with it.
# Never a default; refused in production and on any address beyond loopback, a warning else.
DEV_WEBHOOK_SECRET = "dev-webhook-secret-change-me"
# Secret variables of services other than the one reading its settings (the gateway does not
# know the API's fields but must not hand them out either).
SERVICE_SECRETS = (
    "ALIGNER_SESSION_SECRET",
    "ALIGNER_WEBHOOK_SECRET",
    "ALIGNER_WEBHOOK_SECRETS_KEY",
    "ALIGNER_DATABASE_URL",
)
# Where the secrets generated for a data directory live (``<data_dir>/secrets/<name>``).
SECRETS_DIR = "secrets"


class SettingsError(ValueError):
    """The settings cannot be used (e.g. a default secret in production mode)."""


def resolve_secret(
    value: SecretStr | None,
    *,
    mode: str,
    variable: str,
    published: str | None,
    data_dir: Path,
    file_name: str,
) -> SecretStr:
    """``value`` when configured. In dev mode a missing one is the data directory's own random
    secret (:func:`data_dir_secret`). Production mode refuses a missing or published secret
    (SettingsError naming ``variable``): several hosts must share one from the vault."""
    plain = value.get_secret_value() if value is not None else ""
    if mode == "production" and (not plain or plain == published):
        raise SettingsError(f"{variable} must be set to a non-default value in production mode")
    if value is None:
        return data_dir_secret(data_dir, file_name)
    if plain == published:
        log.warning(
            "%s is the published development secret: anyone can sign with it; unset it "
            "(a random one is kept in the data directory) or set your own",
            variable,
        )
    return value


def data_dir_secret(data_dir: Path, name: str) -> SecretStr:
    """The random secret of this data directory (``secrets/<name>``, mode 0600): made on
    first start, read ever after. Made atomically: a complete file appears under its name or
    none does, and of two processes starting at once both use the first one written."""
    directory = data_dir / SECRETS_DIR
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = directory / name
    if not path.exists():
        fd, staged = tempfile.mkstemp(dir=directory, prefix=f".{name}.")  # mode 0600
        try:
            with os.fdopen(fd, "w", encoding="ascii") as out:
                out.write(secrets.token_urlsafe(32) + "\n")
                out.flush()
                os.fsync(out.fileno())
            try:
                os.link(staged, path)  # never replaces: the first one written wins
                log.info("generated a new secret %s", path)
            except FileExistsError:
                pass
        finally:
            os.unlink(staged)
    if path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SettingsError(f"secret file {path} is readable by others; chmod 600 it")
    plain = path.read_text(encoding="ascii").strip()
    if len(plain) < 32:
        raise SettingsError(f"secret file {path} holds no secret; delete it to make a new one")
    return SecretStr(plain)


def is_loopback(host: str) -> bool:
    """True when ``host`` (a listening address) is reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any interface


LogFormat = Literal["json", "console"]


class LogSettings(BaseSettings):
    """How a process logs (services.common.logs): every service, and the CLI."""

    model_config = SettingsConfigDict(env_prefix="ALIGNER_", extra="ignore")

    mode: Literal["dev", "production"] = "dev"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    # None: JSON lines in production mode (a log shipper reads them), human lines in dev.
    log_format: LogFormat | None = None

    @property
    def log_renderer(self) -> LogFormat:
        if self.log_format is not None:
            return self.log_format
        return "json" if self.mode == "production" else "console"


class BaseServiceSettings(LogSettings):
    data_dir: Path = Path("./data")
    # None means "embedded default under data_dir"; filled in by the validator below.
    database_url: str | None = None
    broker_url: str | None = None
    artifact_dir: Path | None = None
    # Where artifacts live when several hosts share them: ``s3://bucket/prefix`` (an
    # S3-compatible server; credentials from the standard AWS variables or a profile, never
    # here). None: the local ``artifact_dir``.
    artifact_store: str | None = None
    s3_endpoint_url: str | None = None  # MinIO / Ceph / another S3-compatible server
    s3_region: str | None = None
    # The bound of this host's cache of S3 blobs (data_dir/s3-cache), least recently used
    # removed first.
    s3_cache_max_bytes: int = Field(default=S3_CACHE_MAX_BYTES, ge=64 * 1024**2)

    # Signs the webhooks of jobs whose API key has no signing secret of its own (keys created
    # before keys had one); used as its UTF-8 bytes. No default in production.
    webhook_secret: SecretStr | None = None
    # Encrypts each API key's webhook signing secret in the database (any string: a Fernet key
    # is derived from it). Kept out of the database so a copy of it reveals no secret.
    webhook_secrets_key: SecretStr | None = None
    # Each network operation of a delivery waits at most webhook_timeout_s, the whole delivery
    # (connect, send, the answer's headers) at most webhook_deadline_s.
    webhook_timeout_s: float = Field(default=5.0, gt=0)
    webhook_deadline_s: float = Field(default=10.0, gt=0)
    # Deliveries in flight at once per sweeping process (each on its own thread).
    webhook_concurrency: int = Field(default=4, ge=1, le=64)
    webhook_max_attempts: int = Field(default=6, ge=1)
    webhook_backoff_s: float = Field(default=2.0, gt=0)  # delay n = backoff * 4**(n-1)
    # Callback targets allowed although not public (the factory's MES on its own network):
    # host names, addresses or CIDRs, comma-separated: ALIGNER_CALLBACK_ALLOW=mes.plant,10.20.0.0/16
    callback_allow: Annotated[tuple[str, ...], NoDecode] = ()

    # Controller records may name credentials only in environment variables whose names
    # start with credential_env_prefix, and secrets files inside credential_dir (default
    # data_dir/robot-credentials): an admin key cannot point the gateway at another secret
    # of the host (services.common.controllers.CredentialRules).
    credential_env_prefix: str = Field(
        default="ALIGNER_ROBOT_", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$"
    )
    credential_dir: Path | None = None

    # Worker/task limits (shared: the broker's visibility timeout must exceed the hard limit).
    task_soft_time_limit_s: int = Field(default=600, gt=0)
    task_hard_time_limit_s: int = Field(default=660, gt=0)
    job_max_attempts: int = Field(default=3, ge=1)  # deliveries of one stage before `failed`
    upload_max_attempts: int = Field(default=5, ge=1)
    # Most points per input (the engine's defaults, far above real inputs): the API refuses a
    # larger upload (422), a worker fails a job whose input it reads larger.
    max_curve_points: int = Field(default=InputLimits.max_curve_points, gt=0)
    max_model_points: int = Field(default=InputLimits.max_model_points, gt=0)
    # A running stage refreshes its lease every lease/3 s; a stage whose lease expired (its
    # worker died) may be taken over by a redelivered or re-enqueued task.
    job_lease_s: float = Field(default=60.0, gt=0)
    # Jobs still `queued` this long after their last enqueue are enqueued again (the broker may
    # have lost the message, e.g. a Redis restart without persistence).
    requeue_after_s: float = Field(default=300.0, gt=0)
    sweep_interval_s: float = Field(default=2.0, gt=0)
    # Workers write a heartbeat this often; /readyz wants one younger than heartbeat_max_age_s
    # for each queue.
    heartbeat_interval_s: float = Field(default=2.0, gt=0)
    heartbeat_max_age_s: float = Field(default=10.0, gt=0)
    # The embedded broker (kombu's SQLAlchemy transport) is polled. A publish rings the
    # consumers' doorbells (Unix sockets beside the broker file), and an idle consumer polls
    # once a second besides; one that cannot make a doorbell (a data directory path too long
    # for a Unix socket) polls every this many seconds instead. Each poll costs a consuming
    # process about 2.5 ms of CPU (at 0.05 s: ~5 % of a core while idle), and each stage of a
    # job waits half the interval on average.
    broker_poll_interval_s: float = Field(default=0.05, gt=0)
    # The compute worker and the gateway have no API: with a port set, each one's main process
    # serves its host's metrics at http://metrics_host:metrics_port/metrics (unauthenticated:
    # keep it on the service network). The API serves /metrics itself.
    metrics_host: str = "127.0.0.1"
    metrics_port: int | None = Field(default=None, ge=1, le=65535)

    @model_validator(mode="after")
    def _fill_embedded_defaults(self) -> BaseServiceSettings:
        data_dir = self.data_dir.expanduser().resolve()
        self.data_dir = data_dir
        if self.database_url is None:
            self.database_url = f"sqlite:///{data_dir / 'aligner.db'}"
        if self.broker_url is None:
            self.broker_url = f"sqla+sqlite:///{data_dir / 'broker.db'}"
        if self.artifact_dir is None:
            self.artifact_dir = data_dir / "artifacts"
        if self.credential_dir is None:
            self.credential_dir = data_dir / "robot-credentials"
        own = [f"ALIGNER_{name.upper()}" for name in type(self).model_fields]
        if any(var.startswith(self.credential_env_prefix) for var in [*own, *SERVICE_SECRETS]):
            raise SettingsError(
                f"ALIGNER_CREDENTIAL_ENV_PREFIX {self.credential_env_prefix!r} would let "
                "controller records read the service's own settings; use e.g. ALIGNER_ROBOT_"
            )
        if self.artifact_store is not None:
            from services.common.storage import parse_store_url

            try:
                parse_store_url(self.artifact_store)
            except ValueError as exc:
                raise SettingsError(f"ALIGNER_ARTIFACT_STORE: {exc}") from None
        self.webhook_secret = resolve_secret(
            self.webhook_secret,
            mode=self.mode,
            variable="ALIGNER_WEBHOOK_SECRET",
            published=DEV_WEBHOOK_SECRET,
            data_dir=data_dir,
            file_name="webhook",
        )
        self.webhook_secrets_key = resolve_secret(
            self.webhook_secrets_key,
            mode=self.mode,
            variable="ALIGNER_WEBHOOK_SECRETS_KEY",
            published=None,
            data_dir=data_dir,
            file_name="webhook-secrets-key",
        )
        try:
            self.callback_policy  # noqa: B018 (parsed once, here, so a bad entry stops the start)
        except ValueError as exc:
            raise SettingsError(f"ALIGNER_CALLBACK_ALLOW: {exc}") from None
        if self.task_hard_time_limit_s <= self.task_soft_time_limit_s:
            raise SettingsError("task_hard_time_limit_s must be greater than the soft limit")
        return self

    @field_validator("callback_allow", mode="before")
    @classmethod
    def _split_allow_list(cls, value: object) -> object:
        return tuple(value.split(",")) if isinstance(value, str) else value

    @cached_property
    def callback_policy(self) -> CallbackPolicy:
        return CallbackPolicy.parse(self.callback_allow)

    @cached_property
    def webhook_secret_box(self) -> SecretBox:
        """Seals and opens the per-key webhook secrets."""
        assert self.webhook_secrets_key is not None
        return SecretBox(self.webhook_secrets_key.get_secret_value())

    @property
    def webhook_fallback_secret(self) -> bytes:
        assert self.webhook_secret is not None
        return self.webhook_secret.get_secret_value().encode()

    @property
    def db_url(self) -> str:
        assert self.database_url is not None
        return self.database_url

    @property
    def broker(self) -> str:
        assert self.broker_url is not None
        return self.broker_url

    @property
    def credentials_path(self) -> Path:
        assert self.credential_dir is not None
        return self.credential_dir

    @property
    def artifacts_path(self) -> Path:
        assert self.artifact_dir is not None
        return self.artifact_dir

    @property
    def input_limits(self) -> InputLimits:
        return InputLimits(
            max_curve_points=self.max_curve_points, max_model_points=self.max_model_points
        )

    @property
    def is_embedded_broker(self) -> bool:
        return self.broker.startswith("sqla+")

    def ensure_dirs(self) -> None:
        """Create data_dir (embedded SQLite files live there) and the local artifact_dir
        unless the artifacts live in S3, readable by the service's user only: the database
        holds key hashes, job data and webhook bodies. The embedded SQLite files are made
        0600 before SQLite opens them (it gives its journal files the database's mode)."""
        private_dir(self.data_dir)
        if self.artifact_store is None:
            private_dir(self.artifacts_path)
        for url in (self.db_url, self.broker.removeprefix("sqla+")):
            path = sqlite_file(url)
            if path is not None and path.parent == self.data_dir:
                os.close(os.open(path, os.O_CREAT | os.O_WRONLY, 0o600))
                path.chmod(0o600)


def private_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        path.chmod(0o700)
    except PermissionError:  # another user's directory (a mounted volume): leave it
        log.warning("cannot make %s private to this user (chmod 700 it)", path)


def sqlite_file(url: str) -> Path | None:
    """The file of a ``sqlite:///PATH`` URL (None: another database, or in memory)."""
    prefix = "sqlite:///"
    if not url.startswith(prefix) or url == prefix or ":memory:" in url:
        return None
    return Path(url.removeprefix(prefix).split("?", 1)[0])
