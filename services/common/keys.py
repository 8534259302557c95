"""API keys: created once, stored hashed, checked in constant time; each with the secret that
signs its jobs' webhooks (sealed, since the service signs with it; rotated with an overlap).

A key reads ``alk_<id>_<secret>``: the id (public) finds the row, the secret (32 random bytes,
256 bits) is stored as SHA-256 over a per-key random salt and the secret. A slow password hash
(bcrypt, argon2) protects low-entropy human passwords against guessing; a 256-bit random secret
cannot be guessed, so one fast salted hash is enough and keeps every request cheap.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import hmac
import logging
import re
import secrets

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from services.common.models import ApiKey, utcnow
from services.common.repositories import keys as keys_repo
from services.common.secretbox import SecretBox

log = logging.getLogger(__name__)

ROLES = ("mes", "operator", "admin")
WEBHOOK_SECRET_PREFIX = "whsec_"
# last_used_at is written at most this often per key: a key in use every second would
# otherwise cost a database write per request.
LAST_USED_RESOLUTION = dt.timedelta(seconds=60)
_KEY_RE = re.compile(r"^alk_([a-z0-9]{12})_([A-Za-z0-9_-]{43})$")


class KeyRequestError(ValueError):
    """Bad key creation request (unknown role, empty name)."""


class KeyNotFoundError(KeyRequestError):
    """No key with that id."""


class RotationStateError(KeyRequestError):
    """The webhook secret rotation asked for does not fit the key's state (already rotating,
    not rotating, revoked)."""


def _digest(salt: str, secret: str) -> str:
    return hashlib.sha256((salt + ":" + secret).encode()).hexdigest()


def create_key(
    session: Session, *, name: str, role: str, sealed_webhook_secret: str | None = None
) -> tuple[ApiKey, str]:
    """Create and commit a key; returns (row, the full key — shown once, never stored).

    ``sealed_webhook_secret`` (:func:`new_webhook_secret` sealed by a SecretBox) signs the
    webhooks of the key's jobs; without one they are signed with the global secret."""
    if role not in ROLES:
        raise KeyRequestError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    name = name.strip()
    if not name:
        raise KeyRequestError("name must not be empty")
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    salt = secrets.token_hex(16)
    row = ApiKey(
        id=key_id,
        name=name,
        role=role,
        salt=salt,
        secret_sha256=_digest(salt, secret),
        webhook_secret_sealed=sealed_webhook_secret,
    )
    session.add(row)
    session.commit()
    return row, f"alk_{key_id}_{secret}"


def new_webhook_secret() -> str:
    """A Standard Webhooks secret: ``whsec_`` and 32 random bytes in base64."""
    return WEBHOOK_SECRET_PREFIX + base64.b64encode(secrets.token_bytes(32)).decode("ascii")


def rotate_webhook_secret(session: Session, key_id: str, box: SecretBox) -> tuple[ApiKey, str]:
    """Give the key a new webhook secret; until :func:`finish_webhook_rotation` its webhooks
    carry a signature with the previous one too, so the receiver can switch at its pace."""
    row = _live_key(session, key_id)
    if row.webhook_rotation_started_at is not None:
        raise RotationStateError(
            f"key {key_id}: a webhook secret rotation is in progress (started "
            f"{row.webhook_rotation_started_at.isoformat()}); finish it first"
        )
    secret = new_webhook_secret()
    row.webhook_previous_secret_sealed = row.webhook_secret_sealed
    row.webhook_secret_sealed = box.seal(secret)
    row.webhook_rotation_started_at = utcnow()
    session.commit()
    return row, secret


def finish_webhook_rotation(session: Session, key_id: str) -> ApiKey:
    """Stop signing with the previous webhook secret."""
    row = _live_key(session, key_id)
    if row.webhook_rotation_started_at is None:
        raise RotationStateError(f"key {key_id}: no webhook secret rotation is in progress")
    row.webhook_previous_secret_sealed = None
    row.webhook_rotation_started_at = None
    session.commit()
    return row


def webhook_secrets(row: ApiKey | None, box: SecretBox, fallback: bytes) -> list[bytes]:
    """The secrets the webhooks of ``row``'s jobs are signed with, the current one first."""
    if row is None:
        return [fallback]
    current = _secret_bytes(row.webhook_secret_sealed, box, fallback)
    if row.webhook_rotation_started_at is None:
        return [current]
    return [current, _secret_bytes(row.webhook_previous_secret_sealed, box, fallback)]


def _secret_bytes(sealed: str | None, box: SecretBox, fallback: bytes) -> bytes:
    if sealed is None:
        return fallback
    return base64.b64decode(box.open(sealed).removeprefix(WEBHOOK_SECRET_PREFIX))


def _live_key(session: Session, key_id: str) -> ApiKey:
    row = keys_repo.get(session, key_id)
    if row is None:
        raise KeyNotFoundError(f"no key {key_id}")
    if row.revoked_at is not None:
        raise RotationStateError(f"key {key_id} is revoked")
    return row


def authenticate(session: Session, presented: str) -> ApiKey | None:
    """The live key row matching ``presented``, or None."""
    match = _KEY_RE.match(presented.strip())
    if match is None:
        return None
    row = keys_repo.get(session, match.group(1))
    if row is None or row.revoked_at is not None:
        return None
    if not hmac.compare_digest(row.secret_sha256, _digest(row.salt, match.group(2))):
        return None
    note_use(session, row)
    return row


def note_use(session: Session, row: ApiKey) -> None:
    """Record that the key was used now, unless that was recorded less than
    LAST_USED_RESOLUTION ago. Commits; a busy or failing database skips the note (it is
    bookkeeping, never a reason to refuse the request)."""
    now = utcnow()
    if row.last_used_at is not None and now - row.last_used_at < LAST_USED_RESOLUTION:
        return
    try:
        keys_repo.mark_used(session, row.id, now, unless_since=now - LAST_USED_RESOLUTION)
        session.commit()
    except OperationalError as exc:
        session.rollback()
        log.warning("could not record the use of key %s: %s", row.id, exc.orig)


def revoke_key(session: Session, key_id: str) -> ApiKey | None:
    row = keys_repo.get(session, key_id)
    if row is None:
        return None
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.commit()
    return row
