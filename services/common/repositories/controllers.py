"""Queries on controller records (robot gateway)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.common.models import Controller


def get_by_name(session: Session, name: str) -> Controller | None:
    return session.scalars(select(Controller).where(Controller.name == name)).first()


def all_controllers(session: Session) -> list[Controller]:
    return list(session.scalars(select(Controller).order_by(Controller.name)))
