"""metric summaries: one row per (job, metric key) for the ablation table

The table reduces every run's metric to one value (last, best or mean). Reducing the metric rows per query
costs a grouped pass over all of them; `metric_summaries` keeps each run's reduction as it is written (by
`repo.append_metrics`, in the metric rows' transaction), so the table reads one row per run. Existing metric
rows are summarised here.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 21:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "metric_summaries",
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("job_id", sa.String(length=32), nullable=False),
        sa.Column("last_step", sa.Integer(), nullable=False),
        sa.Column("last_value", sa.Float(), nullable=False),
        sa.Column("best", sa.Float(), nullable=False),
        sa.Column("total", sa.Float(), nullable=False),
        sa.Column("count", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("key", "job_id"),
    )
    op.create_index("ix_metric_summaries_job", "metric_summaries", ["job_id"], unique=False)
    # backfill: per (job, key) the aggregates, and the value at the highest step (first written of equal steps)
    op.execute(
        """
        INSERT INTO metric_summaries (key, job_id, last_step, last_value, best, total, count)
        SELECT a.key, a.job_id, a.last_step, m.value, a.best, a.total, a.count
        FROM (
            SELECT key, job_id, MAX(step) AS last_step, MAX(value) AS best, SUM(value) AS total, COUNT(*) AS count
            FROM metrics GROUP BY key, job_id
        ) AS a
        JOIN metrics AS m ON m.id = (
            SELECT MIN(id) FROM metrics AS f WHERE f.key = a.key AND f.job_id = a.job_id AND f.step = a.last_step
        )
        """
    )


def downgrade() -> None:
    op.drop_index("ix_metric_summaries_job", table_name="metric_summaries")
    op.drop_table("metric_summaries")
