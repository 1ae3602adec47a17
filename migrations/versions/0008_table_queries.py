"""the results tables asked for, with when each was last asked: a starting server builds the most recent ones

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-25 06:20:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "table_queries",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("query", sa.Text(), nullable=False),
        sa.Column("asked_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_table_queries_asked_at", "table_queries", ["asked_at"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_table_queries_asked_at", table_name="table_queries")
    op.drop_table("table_queries")
