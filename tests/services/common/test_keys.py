from __future__ import annotations

import pytest
from sqlalchemy.orm import Session, sessionmaker

from services.common import keys
from services.common.models import ApiKey


def test_keys_are_stored_hashed_and_checked(sessions: sessionmaker[Session]) -> None:
    with sessions() as session:
        row, key = keys.create_key(session, name="mes-line-1", role="mes")
        stored = session.get(ApiKey, row.id)
        assert stored is not None
        assert key.split("_")[-1] not in (stored.secret_sha256, stored.salt)
        assert keys.authenticate(session, key) is not None
        assert keys.authenticate(session, key[:-1] + ("A" if key[-1] != "A" else "B")) is None
        assert keys.authenticate(session, "not-a-key") is None
        keys.revoke_key(session, row.id)
        assert keys.authenticate(session, key) is None


def test_bad_key_requests_name_the_problem(sessions: sessionmaker[Session]) -> None:
    with sessions() as session:
        with pytest.raises(keys.KeyRequestError, match="role must be one of"):
            keys.create_key(session, name="x", role="root")
        with pytest.raises(keys.KeyRequestError, match="name must not be empty"):
            keys.create_key(session, name="  ", role="mes")
