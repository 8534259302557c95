"""What the routes get injected: the app context and a database session per request."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from celery import Celery
from fastapi import Request
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from services.api.dashboard.login_guard import LoginGuard
from services.api.settings import ApiSettings
from services.common.storage import ArtifactStore
from services.jobs.messages import Dispatch


@dataclass
class ApiContext:
    settings: ApiSettings
    engine: Engine
    sessions: sessionmaker[Session]
    store: ArtifactStore
    celery: Celery
    dispatch: Dispatch
    login_guard: LoginGuard


def get_context(request: Request) -> ApiContext:
    return request.app.state.context


def get_session(request: Request) -> Iterator[Session]:
    session = get_context(request).sessions()
    try:
        yield session
    finally:
        session.close()
