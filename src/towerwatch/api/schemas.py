"""Request and response models of the REST API, kept apart from the tables.

Datetimes are aware UTC and serialize as ISO 8601 with ``Z``. Responses are built from rows
by the ``from_row`` constructors; FastAPI then dumps them to JSON in pydantic's core.
"""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from towerwatch.storage import models

AlarmKind = Literal["clearance", "device"]
Severity = Literal["notice", "warning", "critical"]
AlarmState = Literal["active", "resolved"]

MAX_COMMENT_CHARS = 2000


class _Out(BaseModel):
    model_config = ConfigDict(frozen=True)


class Alarm(_Out):
    """An alarm: active/resolved and acknowledged/not are separate dimensions."""

    id: int
    fingerprint: str
    kind: AlarmKind
    view: str
    severity: Severity
    message: str | None
    active: bool
    acknowledged: bool
    first_seen: datetime
    last_seen: datetime
    resolved_at: datetime | None
    count: int
    clearance_m: float | None = Field(description="worst (minimum) clearance seen, metres")
    min_clearance_m: float | None
    height_m: float | None
    position_gcs: tuple[float, float, float] | None = Field(
        description="worst-case point [x, y, z] in GCS metres"
    )
    conductor: str | None
    acked_by: str | None
    acked_at: datetime | None
    ack_comment: str | None

    @classmethod
    def fields_from_row(cls, row: models.Alarm) -> dict[str, object]:
        """The field values of an alarm row."""
        return {
            "id": row.id,
            "fingerprint": row.fingerprint,
            "kind": row.kind,
            "view": row.view,
            "severity": row.severity,
            "message": row.message,
            "active": row.active,
            "acknowledged": row.acknowledged,
            "first_seen": row.first_seen,
            "last_seen": row.last_seen,
            "resolved_at": row.resolved_at,
            "count": row.count,
            "clearance_m": row.min_clearance_m,
            "min_clearance_m": row.min_clearance_m,
            "height_m": row.height_m,
            "position_gcs": row.position_gcs,
            "conductor": row.conductor,
            "acked_by": row.acked_by,
            "acked_at": row.acked_at,
            "ack_comment": row.ack_comment,
        }

    @classmethod
    def from_row(cls, row: models.Alarm) -> Alarm:
        """The response model of an alarm row."""
        return cls.model_validate(cls.fields_from_row(row))


class Measurement(_Out):
    """One measured point of an alarm's history (GCS metres, sigmas are 1-sigma)."""

    id: int
    cycle_id: int
    measured_at: datetime
    position_gcs: tuple[float, float, float]
    sigma_gcs_m: tuple[float | None, float | None, float | None]
    height_m: float
    clearance_m: float | None
    clearance_sigma_m: float | None
    clearance_vertical_m: float | None
    clearance_horizontal_m: float | None
    conductor: str | None
    object_class: str | None

    @classmethod
    def from_row(cls, row: models.Measurement) -> Measurement:
        """The response model of a measurement row."""
        return cls(
            id=row.id,
            cycle_id=row.cycle_id,
            measured_at=row.measured_at,
            position_gcs=row.position_gcs,
            sigma_gcs_m=(row.sigma_x_m, row.sigma_y_m, row.sigma_z_m),
            height_m=row.height_m,
            clearance_m=row.clearance_m,
            clearance_sigma_m=row.clearance_sigma_m,
            clearance_vertical_m=row.clearance_vertical_m,
            clearance_horizontal_m=row.clearance_horizontal_m,
            conductor=row.conductor,
            object_class=row.object_class,
        )


class AlarmDetail(Alarm):
    """An alarm with its measurement history, oldest first."""

    measurements: list[Measurement]

    @classmethod
    def from_row(cls, row: models.Alarm) -> AlarmDetail:
        """The detail model of an alarm row with its measurements loaded."""
        fields = cls.fields_from_row(row)
        fields["measurements"] = [Measurement.from_row(m) for m in row.measurements]
        return cls.model_validate(fields)


class AlarmList(_Out):
    """One page of alarms, newest first; pass next_cursor back as ``cursor`` for the next."""

    items: list[Alarm]
    next_cursor: str | None


class AckRequest(BaseModel):
    """Body of an acknowledgement."""

    model_config = ConfigDict(extra="forbid")

    comment: str = Field(min_length=1, max_length=MAX_COMMENT_CHARS)


class Health(_Out):
    """Liveness answer of /healthz."""

    status: Literal["ok"] = "ok"
