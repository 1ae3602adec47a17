"""each job's results generation: the counter's value at the job's last write that can change a results table,
so a cached table brings itself up to date by re-reading only the jobs written since it was built

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25 03:10:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("results_generation", sa.Integer(), nullable=True))
        batch.create_index("ix_jobs_results_generation", ["results_generation"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_index("ix_jobs_results_generation")
        batch.drop_column("results_generation")
