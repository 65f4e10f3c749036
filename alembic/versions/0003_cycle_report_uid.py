"""Cycles: report_uid, the store-and-forward report a cycle row was written from.

A report queued on disk while the database was away is applied when it returns; the unique
uid makes applying it twice (a crash between the commit and removing the file) a no-op.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("cycles") as batch:
        batch.add_column(sa.Column("report_uid", sa.String(length=36), nullable=True))
        batch.create_index("ux_cycles_report_uid", ["report_uid"], unique=True)


def downgrade() -> None:
    # recreate="never": native DROP COLUMN; a batch table copy would cascade-delete the
    # measurements under SQLite's foreign keys (see 0002).
    with op.batch_alter_table("cycles", recreate="never") as batch:
        batch.drop_index("ux_cycles_report_uid")
        batch.drop_column("report_uid")
