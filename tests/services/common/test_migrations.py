"""Schema only through migrations: an empty database upgrades to head and matches the models."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from services.common.db import make_engine, upgrade_to_head
from services.common.models import Base
from tests.support.processes import fresh_postgres_database


def assert_matches_models(url: str) -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            context = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(context, Base.metadata)
            tables = set(inspect(conn).get_table_names())
    finally:
        engine.dispose()
    assert diff == []
    assert {t.name for t in Base.metadata.sorted_tables} | {"alembic_version"} == tables


def test_empty_sqlite_upgrades_to_head_without_diff(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    upgrade_to_head(url)
    assert_matches_models(url)


def test_empty_postgres_upgrades_to_head_without_diff(postgres_url: str) -> None:
    with fresh_postgres_database(postgres_url) as url:
        upgrade_to_head(url)
        assert_matches_models(url)
