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


def test_use_is_recorded_on_the_key_at_most_once_a_minute(
    sessions: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    import datetime as dt

    from services.common.repositories import keys as keys_repo

    with sessions() as session:
        row, key = keys.create_key(session, name="mes-line-1", role="mes")
        assert row.last_used_at is None
    writes: list[dt.datetime] = []
    real_mark = keys_repo.mark_used

    def counted(session: Session, key_id: str, now: dt.datetime, **kwargs: dt.datetime) -> None:
        writes.append(now)
        real_mark(session, key_id, now, **kwargs)

    monkeypatch.setattr(keys_repo, "mark_used", counted)
    for _ in range(20):
        with sessions() as session:
            assert keys.authenticate(session, key) is not None
    with sessions() as session:
        used = session.get(ApiKey, row.id)
        assert used is not None and used.last_used_at == writes[0]
        assert len(writes) == 1
        # A minute later the next use is recorded again; a refused key is never recorded.
        used.last_used_at = writes[0] - keys.LAST_USED_RESOLUTION
        session.commit()
        assert keys.authenticate(session, key[:-1] + ("A" if key[-1] != "A" else "B")) is None
        assert len(writes) == 1
        assert keys.authenticate(session, key) is not None
        assert len(writes) == 2
