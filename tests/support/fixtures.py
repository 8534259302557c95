"""The suite's shared fixtures, loaded as a pytest plugin (``pytest_plugins`` of
``tests/conftest.py``): databases at head, the artifact store, the recording dispatch, and the
one Redis isolation (a database number of its own per pytest-xdist worker, flushed around
each use).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from sqlalchemy import delete, text
from sqlalchemy.orm import Session, sessionmaker

from services.common.db import make_engine, make_session_factory, upgrade_to_head
from services.common.models import Base
from services.common.storage import LocalArtifactStore
from tests.support.processes import fresh_postgres_database

# Redis database numbers: 0 is left alone; each xdist worker gets REDIS_SLOTS of its own.
REDIS_SLOTS = 3


def redis_db_number(slot: int = 0) -> int:
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    assert 0 <= slot < REDIS_SLOTS
    number = 1 + worker * REDIS_SLOTS + slot
    assert number < 16, "more xdist workers than Redis databases"
    return number


@contextlib.contextmanager
def isolated_redis(redis_url: str, slot: int = 0) -> Iterator[str]:
    """The URL of this worker's Redis database ``slot``, empty before and after."""
    url = redis_url.rsplit("/", 1)[0] + f"/{redis_db_number(slot)}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    try:
        yield url
    finally:
        client.flushdb()
        client.close()


@pytest.fixture
def redis_db(redis_url: str) -> Iterator[str]:
    """A Redis database of this test's own (broker, locks), empty before and after."""
    with isolated_redis(redis_url) as url:
        yield url


@pytest.fixture(scope="session")
def migrated_postgres(postgres_url: str) -> Iterator[str]:
    """A fresh PostgreSQL database for this session, migrated to head."""
    with fresh_postgres_database(postgres_url) as url:
        upgrade_to_head(url)
        yield url


@pytest.fixture(scope="session")
def migrated_sqlite(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('sqlite-db') / 'aligner.db'}"
    upgrade_to_head(url)
    return url


def empty_tables(url: str) -> None:
    engine = make_engine(url)
    with engine.begin() as conn:
        if url.startswith("sqlite"):
            for table in reversed(Base.metadata.sorted_tables):
                conn.execute(delete(table))
        else:
            names = ", ".join(t.name for t in Base.metadata.sorted_tables)
            conn.execute(text(f"TRUNCATE {names} RESTART IDENTITY CASCADE"))
    engine.dispose()


@pytest.fixture
def postgres_db(migrated_postgres: str) -> str:
    """The session's PostgreSQL database at head, emptied."""
    empty_tables(migrated_postgres)
    return migrated_postgres


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest) -> str:
    """An empty database at head: SQLite (embedded) and PostgreSQL."""
    url: str = request.getfixturevalue(f"migrated_{request.param}")
    empty_tables(url)
    return url


@pytest.fixture
def sessions(db_url: str) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(db_url)
    yield make_session_factory(engine)
    engine.dispose()


@pytest.fixture
def store(tmp_path: Path) -> LocalArtifactStore:
    return LocalArtifactStore(tmp_path / "artifacts")


class Sent(list[tuple[str, str, str]]):
    """A Dispatch that records what the domain enqueues (the broker itself is tested with a
    real worker): (task, id, queue); the priority and countdown of each send beside."""

    def __init__(self) -> None:
        super().__init__()
        self.priorities: list[int] = []
        self.countdowns: list[float] = []

    def __call__(
        self, task: str, key: str, queue: str, priority: int, *, countdown: float = 0.0
    ) -> None:
        self.append((task, key, queue))
        self.priorities.append(priority)
        self.countdowns.append(countdown)


@pytest.fixture
def sent() -> Sent:
    return Sent()


@pytest.fixture
def api(postgres_db: str, redis_db: str, tmp_path: Path) -> Iterator[Any]:
    """The API on PostgreSQL with a Redis broker no worker consumes (tests count what is
    queued there); an ``Api`` of ``tests.support.api``."""
    from tests.support.api import make_api

    yield from make_api(postgres_db, redis_db, tmp_path / "data", max_upload_bytes=64_000)
