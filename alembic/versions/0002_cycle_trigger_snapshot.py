"""Cycles: trigger, snapshot path, detection count, (view, id) index; measurements: source.

Revision ID: 0002
Revises: 0001
Create Date: 2026-01-02
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Server defaults fill the rows that exist already, so NOT NULL holds on both backends.
    with op.batch_alter_table("cycles") as batch:
        batch.add_column(
            sa.Column("trigger", sa.String(length=16), server_default="schedule", nullable=False)
        )
        batch.add_column(sa.Column("snapshot_path", sa.Text(), nullable=True))
        batch.add_column(sa.Column("detections", sa.Integer(), server_default="0", nullable=False))
        batch.create_index("ix_cycles_view_id", ["view", "id"], unique=False)
    with op.batch_alter_table("measurements") as batch:
        batch.add_column(sa.Column("source", sa.String(length=64), nullable=True))


def downgrade() -> None:
    # recreate="never": native ALTER TABLE ... DROP COLUMN (SQLite >= 3.35). A batch table copy
    # would DROP TABLE cycles, and with foreign_keys=ON SQLite turns that into a DELETE that
    # cascades to every measurement.
    _require_sqlite_drop_column()
    with op.batch_alter_table("measurements", recreate="never") as batch:
        batch.drop_column("source")
    with op.batch_alter_table("cycles", recreate="never") as batch:
        batch.drop_index("ix_cycles_view_id")
        batch.drop_column("detections")
        batch.drop_column("snapshot_path")
        batch.drop_column("trigger")


def _require_sqlite_drop_column() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "sqlite":
        return
    version = bind.exec_driver_sql("SELECT sqlite_version()").scalar_one()
    if tuple(int(part) for part in str(version).split(".")[:2]) < (3, 35):
        raise RuntimeError(
            f"downgrade 0002 needs SQLite >= 3.35 (ALTER TABLE DROP COLUMN), this is {version}"
        )
