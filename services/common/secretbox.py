"""Secrets the service must read back (webhook signing secrets), sealed for the database.

Unlike API keys these cannot be stored as a hash: the service signs with them. They are sealed
with Fernet (AES-128-CBC and HMAC-SHA256, from ``cryptography``) under a key derived from the
``ALIGNER_WEBHOOK_SECRETS_KEY`` setting, which lives outside the database: a copy of the
database, or an admin reading it through the API, reveals no secret.
"""

from __future__ import annotations

import base64

from cryptography.fernet import Fernet, InvalidToken
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

_LABEL = b"aligner webhook signing secrets"


class SecretBoxError(ValueError):
    """A sealed value that this key cannot open (another key, or altered)."""


class SecretBox:
    def __init__(self, passphrase: str) -> None:
        key = HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=_LABEL).derive(
            passphrase.encode()
        )
        self._fernet = Fernet(base64.urlsafe_b64encode(key))

    def seal(self, plain: str) -> str:
        return self._fernet.encrypt(plain.encode()).decode("ascii")

    def open(self, sealed: str) -> str:
        try:
            return self._fernet.decrypt(sealed.encode("ascii")).decode()
        except InvalidToken:
            raise SecretBoxError(
                "a sealed webhook secret does not open with ALIGNER_WEBHOOK_SECRETS_KEY "
                "(was the key changed?)"
            ) from None
