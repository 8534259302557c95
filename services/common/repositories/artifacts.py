"""Queries on artifacts."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from services.common.models import Artifact


def get(session: Session, job_id: str, name: str) -> Artifact | None:
    return session.scalars(
        select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name)
    ).first()


def for_job(session: Session, job_id: str) -> list[Artifact]:
    return list(
        session.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.id))
    )


def input_keys(session: Session, job_id: str) -> dict[str, str]:
    """The store keys of the job's inputs, by artifact name."""
    rows = session.execute(
        select(Artifact.name, Artifact.storage_key).where(
            Artifact.job_id == job_id, Artifact.kind == "input"
        )
    )
    return {name: key for name, key in rows}


def delete_outputs(session: Session, job_id: str) -> None:
    """Drop the rows of a job's computed artifacts (the blobs stay in the store)."""
    session.execute(delete(Artifact).where(Artifact.job_id == job_id, Artifact.kind != "input"))


def replace(session: Session, job_id: str, rows: Sequence[dict[str, Any]]) -> None:
    """Store the job's artifact rows (each a dict of Artifact's columns but ``job_id``), in
    place of any it has under the same names (a stage run again): one DELETE and one INSERT
    for them all, where the ORM sent an INSERT per row."""
    if not rows:
        return
    names = [row["name"] for row in rows]
    session.execute(delete(Artifact).where(Artifact.job_id == job_id, Artifact.name.in_(names)))
    session.execute(insert(Artifact), [{**row, "job_id": job_id} for row in rows])
