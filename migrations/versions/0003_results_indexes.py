"""results indexes: the ablation table's reads served from indexes alone

The table reads one metric key of every run (reduced per job by step), a few param keys of every run and each
run's status and kind. Covering indexes answer each of those reads with one index lookup and no table row:
metrics(key, job_id, step, value), params(key, job_id, value), jobs(id, status, kind).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15 18:00:00
"""

from __future__ import annotations

from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_metrics_key_job_step", "metrics", ["key", "job_id", "step", "value"], unique=False)
    op.create_index("ix_params_key_job", "params", ["key", "job_id", "value"], unique=False)
    op.create_index("ix_jobs_id_status_kind", "jobs", ["id", "status", "kind"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_jobs_id_status_kind", table_name="jobs")
    op.drop_index("ix_params_key_job", table_name="params")
    op.drop_index("ix_metrics_key_job_step", table_name="metrics")
