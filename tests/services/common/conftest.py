from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import text
from sqlalchemy.orm import Session, sessionmaker

from services.common.db import make_engine, make_session_factory
from services.common.models import Base
from services.common.storage import LocalArtifactStore
from tests.services.common.helpers import fresh_postgres_database, upgrade_to_head


@pytest.fixture(scope="session")
def migrated_postgres(postgres_url: str) -> Iterator[str]:
    """A fresh PostgreSQL database for this session, migrated to head."""
    with fresh_postgres_database(postgres_url) as url:
        upgrade_to_head(url)
        yield url


def empty_tables(url: str) -> None:
    engine = make_engine(url)
    with engine.begin() as conn:
        names = ", ".join(t.name for t in Base.metadata.sorted_tables)
        conn.execute(text(f"TRUNCATE {names} RESTART IDENTITY CASCADE"))
    engine.dispose()


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty database at head: SQLite (embedded) and PostgreSQL."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'aligner.db'}"
        upgrade_to_head(url)
        return url
    url: str = request.getfixturevalue("migrated_postgres")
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
    """Records what the service layer enqueues (the broker itself is tested with a real worker):
    (task, job id, queue); the priority of each send in ``priorities``."""

    def __init__(self) -> None:
        super().__init__()
        self.priorities: list[int] = []

    def __call__(self, task: str, job_id: str, queue: str, priority: int) -> None:
        self.append((task, job_id, queue))
        self.priorities.append(priority)


@pytest.fixture
def sent() -> Sent:
    return Sent()
