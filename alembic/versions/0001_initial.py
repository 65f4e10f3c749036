"""Initial schema: calibrations, cycles, alarms, measurements, api_keys, audit.

Revision ID: 0001
Revises:
Create Date: 2026-01-01
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Written by autogenerate, then reviewed: portable types (JSONB on PostgreSQL), boolean
# defaults that both backends accept, partial unique indexes for the "one open" rules.
JSON_T = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "alarms",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fingerprint", sa.String(length=128), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("view", sa.String(length=64), nullable=False),
        sa.Column("severity", sa.String(length=16), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("active", sa.Boolean(), server_default=sa.true(), nullable=False),
        sa.Column("acknowledged", sa.Boolean(), server_default=sa.false(), nullable=False),
        sa.Column("acked_by", sa.String(length=128), nullable=True),
        sa.Column("acked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ack_comment", sa.Text(), nullable=True),
        sa.Column("first_seen", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_seen", sa.DateTime(timezone=True), nullable=False),
        sa.Column("resolved_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("min_clearance_m", sa.Float(), nullable=True),
        sa.Column("count", sa.Integer(), server_default="1", nullable=False),
        sa.Column("clear_cycles", sa.Integer(), server_default="0", nullable=False),
        sa.Column("x_gcs", sa.Float(), nullable=True),
        sa.Column("y_gcs", sa.Float(), nullable=True),
        sa.Column("z_gcs", sa.Float(), nullable=True),
        sa.Column("conductor", sa.String(length=64), nullable=True),
        sa.Column("height_m", sa.Float(), nullable=True),
        sa.Column("snapshot_path", sa.Text(), nullable=True),
        sa.CheckConstraint("kind IN ('clearance', 'device')", name=op.f("ck_alarms_kind")),
        sa.CheckConstraint(
            "severity IN ('notice', 'warning', 'critical')", name=op.f("ck_alarms_severity")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alarms")),
    )
    op.create_index(
        "ix_alarms_acknowledged_last_seen_id",
        "alarms",
        ["acknowledged", "last_seen", "id"],
        unique=False,
    )
    op.create_index(
        "ix_alarms_active_last_seen_id", "alarms", ["active", "last_seen", "id"], unique=False
    )
    op.create_index("ix_alarms_fingerprint", "alarms", ["fingerprint"], unique=False)
    op.create_index("ix_alarms_first_seen", "alarms", ["first_seen"], unique=False)
    op.create_index(
        "ix_alarms_kind_last_seen_id", "alarms", ["kind", "last_seen", "id"], unique=False
    )
    op.create_index("ix_alarms_last_seen_id", "alarms", ["last_seen", "id"], unique=False)
    op.create_index(
        "ix_alarms_severity_last_seen_id", "alarms", ["severity", "last_seen", "id"], unique=False
    )
    op.create_index(
        "ix_alarms_view_last_seen_id", "alarms", ["view", "last_seen", "id"], unique=False
    )
    op.create_index(
        "uq_alarms_fingerprint_active",
        "alarms",
        ["fingerprint"],
        unique=True,
        postgresql_where=sa.text("active"),
        sqlite_where=sa.text("active"),
    )

    op.create_table(
        "api_keys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("digest", sa.String(length=64), nullable=False),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_used", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked", sa.Boolean(), server_default=sa.false(), nullable=False),
        sa.CheckConstraint(
            "role IN ('viewer', 'operator', 'admin')", name=op.f("ck_api_keys_role")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.UniqueConstraint("digest", name=op.f("uq_api_keys_digest")),
    )
    op.create_table(
        "audit",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("who", sa.String(length=128), nullable=False),
        sa.Column("action", sa.String(length=64), nullable=False),
        sa.Column("target", sa.String(length=256), nullable=True),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("details", JSON_T, nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit")),
    )
    op.create_index("ix_audit_at", "audit", ["at"], unique=False)

    op.create_table(
        "calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("view", sa.String(length=64), nullable=False),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
        sa.Column("method", sa.String(length=32), nullable=False),
        sa.Column("rms_px", sa.Float(), nullable=True),
        sa.Column("document", JSON_T, nullable=False),
        sa.Column("active", sa.Boolean(), server_default=sa.false(), nullable=False),
        sa.Column("activated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ptz_poses", JSON_T, nullable=True),
        sa.Column("reference_left_path", sa.Text(), nullable=True),
        sa.Column("reference_right_path", sa.Text(), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibrations")),
    )
    op.create_index(
        "ix_calibrations_view_created", "calibrations", ["view", "created"], unique=False
    )
    op.create_index(
        "uq_calibrations_view_active",
        "calibrations",
        ["view"],
        unique=True,
        postgresql_where=sa.text("active"),
        sqlite_where=sa.text("active"),
    )

    op.create_table(
        "cycles",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("view", sa.String(length=64), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=True),
        sa.Column("started", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished", sa.DateTime(timezone=True), nullable=True),
        sa.Column("state", sa.String(length=16), server_default="running", nullable=False),
        sa.Column("outcome", sa.String(length=32), nullable=True),
        sa.Column("fault", sa.Text(), nullable=True),
        sa.Column("capture_left_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("capture_right_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("skew_s", sa.Float(), nullable=True),
        sa.Column("ptz_poses", JSON_T, nullable=True),
        sa.Column("registration_residual_px", sa.Float(), nullable=True),
        sa.Column("stage_timings_s", JSON_T, nullable=True),
        sa.CheckConstraint(
            "state IN ('running', 'done', 'interrupted')", name=op.f("ck_cycles_state")
        ),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["calibrations.id"],
            name=op.f("fk_cycles_calibration_id_calibrations"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_cycles")),
    )
    op.create_index(op.f("ix_cycles_calibration_id"), "cycles", ["calibration_id"], unique=False)
    op.create_index("ix_cycles_started", "cycles", ["started"], unique=False)
    op.create_index("ix_cycles_view_started", "cycles", ["view", "started"], unique=False)

    op.create_table(
        "measurements",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("cycle_id", sa.Integer(), nullable=False),
        sa.Column("alarm_id", sa.Integer(), nullable=True),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("x_gcs", sa.Float(), nullable=False),
        sa.Column("y_gcs", sa.Float(), nullable=False),
        sa.Column("z_gcs", sa.Float(), nullable=False),
        sa.Column("sigma_x_m", sa.Float(), nullable=True),
        sa.Column("sigma_y_m", sa.Float(), nullable=True),
        sa.Column("sigma_z_m", sa.Float(), nullable=True),
        sa.Column("height_m", sa.Float(), nullable=False),
        sa.Column("clearance_m", sa.Float(), nullable=True),
        sa.Column("clearance_sigma_m", sa.Float(), nullable=True),
        sa.Column("clearance_vertical_m", sa.Float(), nullable=True),
        sa.Column("clearance_vertical_sigma_m", sa.Float(), nullable=True),
        sa.Column("clearance_horizontal_m", sa.Float(), nullable=True),
        sa.Column("clearance_horizontal_sigma_m", sa.Float(), nullable=True),
        sa.Column("conductor", sa.String(length=64), nullable=True),
        sa.Column("object_class", sa.String(length=32), nullable=True),
        sa.ForeignKeyConstraint(
            ["alarm_id"],
            ["alarms.id"],
            name=op.f("fk_measurements_alarm_id_alarms"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["cycle_id"],
            ["cycles.id"],
            name=op.f("fk_measurements_cycle_id_cycles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_measurements")),
    )
    op.create_index("ix_measurements_alarm_id_id", "measurements", ["alarm_id", "id"], unique=False)
    op.create_index(op.f("ix_measurements_cycle_id"), "measurements", ["cycle_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_measurements_cycle_id"), table_name="measurements")
    op.drop_index("ix_measurements_alarm_id_id", table_name="measurements")

    op.drop_table("measurements")
    op.drop_index("ix_cycles_view_started", table_name="cycles")
    op.drop_index("ix_cycles_started", table_name="cycles")
    op.drop_index(op.f("ix_cycles_calibration_id"), table_name="cycles")

    op.drop_table("cycles")
    op.drop_index(
        "uq_calibrations_view_active",
        table_name="calibrations",
        postgresql_where=sa.text("active"),
        sqlite_where=sa.text("active"),
    )
    op.drop_index("ix_calibrations_view_created", table_name="calibrations")

    op.drop_table("calibrations")
    op.drop_index("ix_audit_at", table_name="audit")

    op.drop_table("audit")
    op.drop_table("api_keys")
    op.drop_index(
        "uq_alarms_fingerprint_active",
        table_name="alarms",
        postgresql_where=sa.text("active"),
        sqlite_where=sa.text("active"),
    )
    op.drop_index("ix_alarms_view_last_seen_id", table_name="alarms")
    op.drop_index("ix_alarms_severity_last_seen_id", table_name="alarms")
    op.drop_index("ix_alarms_last_seen_id", table_name="alarms")
    op.drop_index("ix_alarms_kind_last_seen_id", table_name="alarms")
    op.drop_index("ix_alarms_first_seen", table_name="alarms")
    op.drop_index("ix_alarms_fingerprint", table_name="alarms")
    op.drop_index("ix_alarms_active_last_seen_id", table_name="alarms")
    op.drop_index("ix_alarms_acknowledged_last_seen_id", table_name="alarms")

    op.drop_table("alarms")
