"""webhook secrets per API key (sealed, with rotation); a webhook-id per delivery

Revision ID: 0005_webhook_secrets
Revises: 0004_worker_heartbeats
Create Date: 2026-12-17 08:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import services.common.models

revision: str = "0005_webhook_secrets"
down_revision: str | None = "0004_worker_heartbeats"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.add_column(sa.Column("webhook_secret_sealed", sa.Text(), nullable=True))
        batch_op.add_column(sa.Column("webhook_previous_secret_sealed", sa.Text(), nullable=True))
        batch_op.add_column(
            sa.Column(
                "webhook_rotation_started_at",
                services.common.models.UTCDateTime(timezone=True),
                nullable=True,
            )
        )
    with op.batch_alter_table("webhook_deliveries", schema=None) as batch_op:
        batch_op.add_column(sa.Column("message_id", sa.String(length=64), nullable=True))
    # Deliveries written before: an id of their own, stable for their retries.
    op.execute("UPDATE webhook_deliveries SET message_id = 'msg_legacy_' || CAST(id AS TEXT)")
    with op.batch_alter_table("webhook_deliveries", schema=None) as batch_op:
        batch_op.alter_column("message_id", existing_type=sa.String(length=64), nullable=False)
        batch_op.create_unique_constraint(
            batch_op.f("uq_webhook_deliveries_message_id"), ["message_id"]
        )


def downgrade() -> None:
    with op.batch_alter_table("webhook_deliveries", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_webhook_deliveries_message_id"), type_="unique")
        batch_op.drop_column("message_id")
    with op.batch_alter_table("api_keys", schema=None) as batch_op:
        batch_op.drop_column("webhook_rotation_started_at")
        batch_op.drop_column("webhook_previous_secret_sealed")
        batch_op.drop_column("webhook_secret_sealed")
