"""SQLAlchemy 2.x declarative models of the towerwatch database.

Times are stored as UTC; the :class:`UTCDateTime` type refuses naive datetimes on the way in
and always hands back timezone-aware UTC datetimes. Positions are GCS metres (z up).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    false,
    text,
    true,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

# Stable constraint names: alembic can drop what it created, on SQLite too (batch mode).
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

ALARM_KINDS = ("clearance", "device")
SEVERITIES = ("notice", "warning", "critical")
ROLES = ("viewer", "operator", "admin")
CYCLE_STATES = ("running", "done", "interrupted")

JSONType = JSON().with_variant(JSONB(), "postgresql")


def utcnow() -> datetime:
    """The current time as an aware UTC datetime."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored as UTC; naive values are refused, results are aware UTC."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Convert an aware datetime to UTC (naive UTC for SQLite, which has no zone)."""
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value!r}: pass an aware UTC datetime")
        value = value.astimezone(UTC)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(
        self,
        value: datetime | None,
        dialect: Dialect,  # noqa: ARG002 (TypeDecorator's signature)
    ) -> datetime | None:
        """Hand back an aware UTC datetime."""
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


def _one_of(column: str, values: tuple[str, ...]) -> CheckConstraint:
    allowed = ", ".join(f"'{v}'" for v in values)
    return CheckConstraint(f"{column} IN ({allowed})", name=column)


class Base(DeclarativeBase):
    """Declarative base with the project's naming convention."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSONType}


class Calibration(Base):
    """A stereo calibration of one view; at most one is active per view."""

    __tablename__ = "calibrations"
    __table_args__ = (
        Index(
            "uq_calibrations_view_active",
            "view",
            unique=True,
            postgresql_where=text("active"),
            sqlite_where=text("active"),
        ),
        Index("ix_calibrations_view_created", "view", "created"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    view: Mapped[str] = mapped_column(String(64))
    created: Mapped[datetime] = mapped_column(default=utcnow)
    method: Mapped[str] = mapped_column(String(32))
    rms_px: Mapped[float | None] = mapped_column(Float)
    document: Mapped[dict[str, Any]] = mapped_column(JSONType)
    active: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    activated_at: Mapped[datetime | None]
    ptz_poses: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    reference_left_path: Mapped[str | None] = mapped_column(Text)
    reference_right_path: Mapped[str | None] = mapped_column(Text)


class Cycle(Base):
    """One surveillance cycle of one view: what was captured, how long each stage took."""

    __tablename__ = "cycles"
    __table_args__ = (
        _one_of("state", CYCLE_STATES),
        Index("ix_cycles_view_started", "view", "started"),
        Index("ix_cycles_started", "started"),
        # Keyset pagination, newest first per view: (view, id DESC).
        Index("ix_cycles_view_id", "view", "id"),
        Index("ux_cycles_report_uid", "report_uid", unique=True),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    view: Mapped[str] = mapped_column(String(64))
    calibration_id: Mapped[int | None] = mapped_column(
        ForeignKey("calibrations.id", ondelete="SET NULL"), index=True
    )
    started: Mapped[datetime] = mapped_column(default=utcnow)
    finished: Mapped[datetime | None]
    state: Mapped[str] = mapped_column(String(16), default="running", server_default="running")
    outcome: Mapped[str | None] = mapped_column(String(32))
    fault: Mapped[str | None] = mapped_column(Text)
    capture_left_at: Mapped[datetime | None]
    capture_right_at: Mapped[datetime | None]
    skew_s: Mapped[float | None] = mapped_column(Float)
    ptz_poses: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    registration_residual_px: Mapped[float | None] = mapped_column(Float)
    stage_timings_s: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    # "schedule" | "manual" | "api" (storage.cycles.CYCLE_TRIGGERS).
    trigger: Mapped[str] = mapped_column(String(16), default="schedule", server_default="schedule")
    snapshot_path: Mapped[str | None] = mapped_column(Text)  # relative to the tower's data_dir
    detections: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # The store-and-forward report this row was written from (storage.forward); unique.
    report_uid: Mapped[str | None] = mapped_column(String(36))
    # Burst pre-processing per side ({frames, used, refused: [{index, reason}], moved, note});
    # null when the view's [views.preprocess] is off (monitoring.cycle.Preprocessed).
    preprocess: Mapped[dict[str, Any] | None] = mapped_column(JSONType)

    measurements: Mapped[list[Measurement]] = relationship(
        back_populates="cycle", cascade="all, delete-orphan", passive_deletes=True
    )


class Alarm(Base):
    """A clearance or device alarm; active/returned-to-normal and acked/not are separate."""

    __tablename__ = "alarms"
    __table_args__ = (
        _one_of("kind", ALARM_KINDS),
        _one_of("severity", SEVERITIES),
        # One open (active) alarm per fingerprint; a resolved one may recur as a new alarm.
        Index(
            "uq_alarms_fingerprint_active",
            "fingerprint",
            unique=True,
            postgresql_where=text("active"),
            sqlite_where=text("active"),
        ),
        Index("ix_alarms_fingerprint", "fingerprint"),
        # Keyset pagination, newest first: (last_seen DESC, id DESC), optionally after a filter.
        Index("ix_alarms_last_seen_id", "last_seen", "id"),
        Index("ix_alarms_active_last_seen_id", "active", "last_seen", "id"),
        Index("ix_alarms_acknowledged_last_seen_id", "acknowledged", "last_seen", "id"),
        Index("ix_alarms_kind_last_seen_id", "kind", "last_seen", "id"),
        Index("ix_alarms_severity_last_seen_id", "severity", "last_seen", "id"),
        Index("ix_alarms_view_last_seen_id", "view", "last_seen", "id"),
        Index("ix_alarms_first_seen", "first_seen"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    fingerprint: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16))
    view: Mapped[str] = mapped_column(String(64))
    severity: Mapped[str] = mapped_column(String(16))
    message: Mapped[str | None] = mapped_column(Text)
    active: Mapped[bool] = mapped_column(Boolean, default=True, server_default=true())
    acknowledged: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    acked_by: Mapped[str | None] = mapped_column(String(128))
    acked_at: Mapped[datetime | None]
    ack_comment: Mapped[str | None] = mapped_column(Text)
    first_seen: Mapped[datetime]
    last_seen: Mapped[datetime]
    resolved_at: Mapped[datetime | None]
    min_clearance_m: Mapped[float | None] = mapped_column(Float)
    count: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    clear_cycles: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    x_gcs: Mapped[float | None] = mapped_column(Float)
    y_gcs: Mapped[float | None] = mapped_column(Float)
    z_gcs: Mapped[float | None] = mapped_column(Float)
    conductor: Mapped[str | None] = mapped_column(String(64))
    height_m: Mapped[float | None] = mapped_column(Float)
    snapshot_path: Mapped[str | None] = mapped_column(Text)

    measurements: Mapped[list[Measurement]] = relationship(
        back_populates="alarm", order_by="Measurement.id", passive_deletes=True
    )

    @property
    def position_gcs(self) -> tuple[float, float, float] | None:
        """The alarm's worst-case point in GCS metres, or None (device alarms)."""
        if self.x_gcs is None or self.y_gcs is None or self.z_gcs is None:
            return None
        return (self.x_gcs, self.y_gcs, self.z_gcs)


class Measurement(Base):
    """One measured candidate point of a cycle: position, height and clearance in GCS."""

    __tablename__ = "measurements"
    __table_args__ = (Index("ix_measurements_alarm_id_id", "alarm_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    cycle_id: Mapped[int] = mapped_column(ForeignKey("cycles.id", ondelete="CASCADE"), index=True)
    alarm_id: Mapped[int | None] = mapped_column(ForeignKey("alarms.id", ondelete="SET NULL"))
    measured_at: Mapped[datetime] = mapped_column(default=utcnow)
    x_gcs: Mapped[float] = mapped_column(Float)
    y_gcs: Mapped[float] = mapped_column(Float)
    z_gcs: Mapped[float] = mapped_column(Float)
    sigma_x_m: Mapped[float | None] = mapped_column(Float)
    sigma_y_m: Mapped[float | None] = mapped_column(Float)
    sigma_z_m: Mapped[float | None] = mapped_column(Float)
    height_m: Mapped[float] = mapped_column(Float)
    clearance_m: Mapped[float | None] = mapped_column(Float)
    clearance_sigma_m: Mapped[float | None] = mapped_column(Float)
    clearance_vertical_m: Mapped[float | None] = mapped_column(Float)
    clearance_vertical_sigma_m: Mapped[float | None] = mapped_column(Float)
    clearance_horizontal_m: Mapped[float | None] = mapped_column(Float)
    clearance_horizontal_sigma_m: Mapped[float | None] = mapped_column(Float)
    conductor: Mapped[str | None] = mapped_column(String(64))
    object_class: Mapped[str | None] = mapped_column(String(32))
    source: Mapped[str | None] = mapped_column(String(64))  # detector name, e.g. "baseline"

    cycle: Mapped[Cycle] = relationship(back_populates="measurements")
    alarm: Mapped[Alarm | None] = relationship(back_populates="measurements")

    @property
    def position_gcs(self) -> tuple[float, float, float]:
        """The measured point in GCS metres."""
        return (self.x_gcs, self.y_gcs, self.z_gcs)


class ApiKey(Base):
    """An API key, stored only as its SHA-256 digest (hex)."""

    __tablename__ = "api_keys"
    __table_args__ = (_one_of("role", ROLES),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    role: Mapped[str] = mapped_column(String(16))
    digest: Mapped[str] = mapped_column(String(64), unique=True)
    created: Mapped[datetime] = mapped_column(default=utcnow)
    last_used: Mapped[datetime | None]
    revoked: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class Audit(Base):
    """An audit row: who did what to which target, and when."""

    __tablename__ = "audit"
    __table_args__ = (Index("ix_audit_at", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    who: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str | None] = mapped_column(String(256))
    at: Mapped[datetime] = mapped_column(default=utcnow)
    details: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
