"""results at 100k runs: covering indexes for the table's joins and the jobs list's filtered pages, and the
results generation counter a cached table is checked against

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25 00:05:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

INDEXES = [
    ("ix_jobs_kind_created", "jobs", ["kind", "created_at", "id"]),
    ("ix_jobs_status_created", "jobs", ["status", "created_at", "id"]),
    ("ix_jobs_kind_status_created", "jobs", ["kind", "status", "created_at", "id"]),
    ("ix_metric_summaries_cover", "metric_summaries", ["key", "job_id", "last_value", "best", "total", "count"]),
    ("ix_params_job_key_value", "params", ["job_id", "key", "value"]),
]


def upgrade() -> None:
    for name, table, columns in INDEXES:
        op.create_index(name, table, columns, unique=False)
    op.create_table(
        "results_generation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("value", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.execute("INSERT INTO results_generation (id, value) VALUES (1, 0)")


def downgrade() -> None:
    op.drop_table("results_generation")
    for name, table, _ in reversed(INDEXES):
        op.drop_index(name, table_name=table)
