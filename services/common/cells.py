"""Cell profiles: validated by the engine's parser, stored as the file's text."""

from __future__ import annotations

import hashlib
import re

from sqlalchemy.orm import Session

from services.common.models import Cell, utcnow
from services.common.repositories import cells as cells_repo

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]{0,63}$")


class CellProfileError(ValueError):
    """The profile text or its name is not valid (message names the problem)."""


def upsert_cell(session: Session, *, name: str, filename: str, content: str) -> tuple[Cell, bool]:
    """Validate with aligner_engine.cell.parse_cell_profile, then create or replace; commits.
    Returns (row, created)."""
    from aligner_engine.cell import parse_cell_profile
    from aligner_engine.errors import AlignerInputError

    if not _NAME_RE.match(name):
        raise CellProfileError(
            f"cell name {name!r} must start with a letter and use letters, digits, _ . - "
            "(at most 64)"
        )
    try:
        parse_cell_profile(content, source=filename)
    except AlignerInputError as exc:
        raise CellProfileError(str(exc)) from exc
    digest = hashlib.sha256(content.encode()).hexdigest()
    row = cells_repo.get(session, name)
    created = row is None
    if row is None:
        row = Cell(name=name, filename=filename, content=content, sha256=digest)
        session.add(row)
    else:
        row.filename = filename
        row.content = content
        row.sha256 = digest
        row.updated_at = utcnow()
    session.commit()
    return row, created
