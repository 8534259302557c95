"""What a worker process (compute or gateway) opens once: database engine, sessions, store."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from services.common.db import make_engine, make_session_factory
from services.common.settings import BaseServiceSettings
from services.common.storage import ArtifactStore, open_store


@dataclass
class ServiceContext:
    """Created lazily in each worker process (after the fork), so no connection crosses it."""

    settings: BaseServiceSettings

    @cached_property
    def engine(self) -> Engine:
        return make_engine(self.settings.db_url)

    @cached_property
    def sessions(self) -> sessionmaker[Session]:
        return make_session_factory(self.engine)

    @cached_property
    def store(self) -> ArtifactStore:
        return open_store(self.settings)
