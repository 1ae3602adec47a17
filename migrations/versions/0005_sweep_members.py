"""sweep members: a sweep's cells and the job that answers each, created for it or reused

A sweep used to own its children through `jobs.parent_id`, so resubmitting a partly failed sweep ran every
cell again. `sweep_members` maps each cell (its position in the grid) to the job that answers it: a child the
sweep created, or an earlier job of the same kind and config hash that had succeeded (`reused`). Existing
sweeps' children are entered as their own members, in creation order.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24 23:10:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "sweep_members",
        sa.Column("sweep_id", sa.String(length=32), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.String(length=32), nullable=False),
        sa.Column("reused", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(["sweep_id"], ["jobs.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("sweep_id", "position"),
    )
    op.create_index("ix_sweep_members_job", "sweep_members", ["job_id"], unique=False)
    bind = op.get_bind()
    rows = bind.execute(
        sa.text(
            "SELECT c.parent_id, c.id FROM jobs AS c JOIN jobs AS p ON p.id = c.parent_id "
            "WHERE p.kind = 'sweep' ORDER BY c.parent_id, c.created_at, c.id"
        )
    ).all()
    position: dict[str, int] = {}
    members = []
    for sweep_id, job_id in rows:
        position[sweep_id] = position.get(sweep_id, -1) + 1
        members.append({"sweep_id": sweep_id, "position": position[sweep_id], "job_id": job_id, "reused": False})
    if members:
        table = sa.table(
            "sweep_members",
            sa.column("sweep_id", sa.String),
            sa.column("position", sa.Integer),
            sa.column("job_id", sa.String),
            sa.column("reused", sa.Boolean),
        )
        op.bulk_insert(table, members)


def downgrade() -> None:
    op.drop_index("ix_sweep_members_job", table_name="sweep_members")
    op.drop_table("sweep_members")
