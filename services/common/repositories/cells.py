"""Queries on cell profiles."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.common.models import Cell


def get(session: Session, name: str) -> Cell | None:
    return session.get(Cell, name)


def all_cells(session: Session) -> list[Cell]:
    return list(session.scalars(select(Cell).order_by(Cell.name)))
