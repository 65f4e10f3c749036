"""Cycles: preprocess, what the burst pre-processing made of each camera's frames.

Per side (``{"left": {...}, "right": {...}}``): ``frames`` grabbed, ``used`` (indices averaged),
``refused`` (``[{"index", "reason"}]``, left out by anti-shake), ``moved`` (refused indices that
shifted beyond the limit) and ``note`` (why the first frame went out as grabbed). Null when the
view's pre-processing is off, and for the rows that exist already.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-13
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

JSON_T = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    # recreate="never" both ways: a nullable column is a plain ALTER TABLE ... ADD COLUMN, and
    # a batch table copy would cascade-delete the measurements under SQLite's foreign keys
    # (see 0002).
    with op.batch_alter_table("cycles", recreate="never") as batch:
        batch.add_column(sa.Column("preprocess", JSON_T, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("cycles", recreate="never") as batch:
        batch.drop_column("preprocess")
