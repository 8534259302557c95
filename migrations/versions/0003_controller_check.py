"""controllers: the last connection test, run by the gateway and stored on the row

Revision ID: 0003_controller_check
Revises: 0002
Create Date: 2026-12-17 06:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import services.common.models

revision: str = "0003_controller_check"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("controllers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("check_state", sa.String(length=16), nullable=True))
        batch_op.add_column(
            sa.Column(
                "check_requested_at",
                services.common.models.UTCDateTime(timezone=True),
                nullable=True,
            )
        )
        batch_op.add_column(
            sa.Column(
                "checked_at", services.common.models.UTCDateTime(timezone=True), nullable=True
            )
        )
        batch_op.add_column(sa.Column("check_result", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("controllers", schema=None) as batch_op:
        batch_op.drop_column("check_result")
        batch_op.drop_column("checked_at")
        batch_op.drop_column("check_requested_at")
        batch_op.drop_column("check_state")
