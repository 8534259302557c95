"""jobs.path_status: the path stage's own verdict

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17 05:45:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("path_status", sa.String(length=16), nullable=True))
        batch_op.create_index(batch_op.f("ix_jobs_path_status"), ["path_status"], unique=False)
    # Paths planned before the column existed had no verdict of their own: they were ok.
    op.execute(
        "UPDATE jobs SET path_status = 'ok' WHERE id IN (SELECT job_id FROM toolpath_summaries)"
    )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_jobs_path_status"))
        batch_op.drop_column("path_status")
