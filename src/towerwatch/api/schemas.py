"""Request and response models of the REST API, kept apart from the tables.

Datetimes are aware UTC and serialize as ISO 8601 with ``Z``. Responses are built from rows
by the ``from_row`` constructors; FastAPI then dumps them to JSON in pydantic's core.
"""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from towerwatch.monitoring.service import CameraHealth, ViewRuntime
from towerwatch.storage import models

AlarmKind = Literal["clearance", "device"]
Severity = Literal["notice", "warning", "critical"]
AlarmState = Literal["active", "resolved"]
ObjectClass = Literal["tree", "crane", "building", "vehicle", "other"]
CalibrationMethod = Literal["resection", "planes"]

MAX_COMMENT_CHARS = 2000
# Ids are 32-bit integers on PostgreSQL: larger ones cannot exist and must not reach the driver.
MAX_ROW_ID = 2**31 - 1
# Same rule as config.models.Name, so every configured view name is accepted.
VIEW_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
ViewName = Annotated[str, Field(pattern=VIEW_NAME_PATTERN, description="view name")]
MAX_ABS_PIXEL = 1e5
Pixel = Annotated[float, Field(ge=-MAX_ABS_PIXEL, le=MAX_ABS_PIXEL, allow_inf_nan=False)]
SIDES = ("left", "right")
MAX_SOURCE_CHARS = 64  # the measurements.source column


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
    # A list of 3, not a tuple: an optional tuple's prefixItems inside anyOf trips schema tools
    position_gcs: Annotated[list[float], Field(min_length=3, max_length=3)] | None = Field(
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
    source: str | None = Field(description="what found the point: detector name, operator, ...")
    alarm_id: int | None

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
            source=row.source,
            alarm_id=row.alarm_id,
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


class Problem(_Out):
    """An error answer: what went wrong, in one line."""

    detail: str


# What every route behind an API key may answer besides its own codes.
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": Problem, "description": "missing, unknown or revoked API key"},
    403: {"model": Problem, "description": "the key's role is too low for this route"},
    413: {"model": Problem, "description": "the request body is larger than allowed"},
    429: {"model": Problem, "description": "too many failed authentications from this address"},
    503: {"model": Problem, "description": "the database (or the daemon) is unavailable"},
}


# -- cycles -------------------------------------------------------------------------------


class PreprocessRefusal(_Out):
    """A frame of a burst that anti-shake left out, and why."""

    index: int = Field(description="burst index (0: the first pair's frame)")
    reason: str


class PreprocessSide(_Out):
    """What pre-processing made of one camera's burst."""

    frames: int = Field(description="frames grabbed")
    used: list[int] = Field(description="burst indices averaged into the image")
    refused: list[PreprocessRefusal] = Field(description="frames left out by anti-shake")
    moved: list[int] = Field(description="refused indices that shifted beyond the sway limit")
    note: str | None = Field(description="why the first frame went out as grabbed, when it did")


class Cycle(_Out):
    """One surveillance cycle of a view: capture, registration, timings, outcome."""

    id: int
    view: str
    calibration_id: int | None
    trigger: str
    state: str = Field(description="running, done or interrupted")
    started: datetime
    finished: datetime | None
    outcome: str | None = Field(
        description="clear, alarm, device_fault, not_measured or interrupted; null while running"
    )
    fault: str | None
    capture_left_at: datetime | None
    capture_right_at: datetime | None
    skew_s: float | None = Field(description="capture time difference right - left, seconds")
    ptz_poses: dict[str, Any] | None
    registration_residual_px: float | None
    stage_timings_s: dict[str, float] | None
    detections: int = Field(description="candidate points the detectors reported")
    has_snapshot: bool
    preprocess: dict[str, PreprocessSide] | None = Field(
        default=None,
        description="per side (left, right), the burst pre-processing; null when it is off",
    )

    @classmethod
    def fields_from_row(cls, row: models.Cycle) -> dict[str, object]:
        """The field values of a cycle row."""
        return {
            "id": row.id,
            "view": row.view,
            "calibration_id": row.calibration_id,
            "trigger": row.trigger,
            "state": row.state,
            "started": row.started,
            "finished": row.finished,
            "outcome": row.outcome,
            "fault": row.fault,
            "capture_left_at": row.capture_left_at,
            "capture_right_at": row.capture_right_at,
            "skew_s": row.skew_s,
            "ptz_poses": row.ptz_poses,
            "registration_residual_px": row.registration_residual_px,
            "stage_timings_s": row.stage_timings_s,
            "detections": row.detections,
            "has_snapshot": row.snapshot_path is not None,
            "preprocess": row.preprocess,
        }

    @classmethod
    def from_row(cls, row: models.Cycle) -> Cycle:
        """The response model of a cycle row."""
        return cls.model_validate(cls.fields_from_row(row))


class CycleDetail(Cycle):
    """A cycle with the points it measured."""

    measurements: list[Measurement]

    @classmethod
    def from_row(cls, row: models.Cycle) -> CycleDetail:
        """The detail model of a cycle row with its measurements loaded."""
        fields = cls.fields_from_row(row)
        fields["measurements"] = [Measurement.from_row(m) for m in row.measurements]
        return cls.model_validate(fields)


class CycleList(_Out):
    """One page of cycles, newest first; pass next_before back as ``before`` for the next."""

    items: list[Cycle]
    next_before: int | None


class CycleRunRequest(BaseModel):
    """Body of "run a cycle now"."""

    model_config = ConfigDict(extra="forbid")

    view: ViewName


# -- status -------------------------------------------------------------------------------

# user:password@ in a URL, and key=value secrets: never shown, even if a message carries one.
_URL_USERINFO = re.compile(r"(?i)\b([a-z][a-z0-9+.-]*://)[^\s/@]*@")
_SECRET_PAIR = re.compile(r"(?i)\b(password|passwd|pwd|secret|token)=[^\s&;,]*")


def redact_secrets(text: str | None) -> str | None:
    """Text with URL credentials and password=... values masked (defence in depth).

    >>> redact_secrets("rtsp://admin:hunter2@10.0.0.5/Streaming password=x")
    'rtsp://***@10.0.0.5/Streaming password=***'
    """
    if text is None:
        return None
    return _SECRET_PAIR.sub(r"\1=***", _URL_USERINFO.sub(r"\1***@", text))


class CameraStatus(_Out):
    """One camera as the daemon last saw it (never any credentials)."""

    name: str
    online: bool
    stream_state: str
    last_frame_age_s: float | None
    last_error: str | None
    checked_at: datetime | None
    pan_deg: float | None
    tilt_deg: float | None
    zoom: float | None

    @classmethod
    def from_health(cls, health: CameraHealth) -> CameraStatus:
        """The status model of a camera's health record."""
        return cls(
            name=health.name,
            online=health.online,
            stream_state=health.stream_state,
            last_frame_age_s=health.last_frame_age_s,
            last_error=redact_secrets(health.last_error),
            checked_at=health.checked_at,
            pan_deg=health.pan_deg,
            tilt_deg=health.tilt_deg,
            zoom=health.zoom,
        )


class ActiveCalibrationRef(_Out):
    """The active calibration of a view, in short."""

    id: int
    created: datetime
    method: str
    rms_px: float | None = Field(description="reprojection RMS of the worse camera, pixels")
    activated_at: datetime | None

    @classmethod
    def from_row(cls, row: models.Calibration) -> ActiveCalibrationRef:
        """The short model of a calibration row."""
        return cls(
            id=row.id,
            created=row.created,
            method=row.method,
            rms_px=row.rms_px,
            activated_at=row.activated_at,
        )


class RelativeOrientationStatus(_Out):
    """How the daemon moved the survey calibration onto the reference pair's tie points."""

    accepted: bool
    reason: str = Field(description="why the survey calibration was kept as stored; empty if not")
    tie_points: int
    inliers: int
    rms_before_px: float | None = Field(
        description="epipolar distance RMS of the inliers, as surveyed"
    )
    rms_after_px: float | None = Field(description="and after the update")
    prior_chi2: float | None = Field(description="the change's Mahalanobis^2 under the survey")
    prior_p: float | None
    max_before_px: float | None
    sigma_px: float | None = Field(description="the tie points' sigma the update weighed them with")


class ViewStatus(_Out):
    """One view: its schedule (null without a daemon), last cycle and active calibration."""

    name: str
    enabled: bool | None
    interval_s: float | None
    running: bool | None
    next_run: datetime | None
    pending_flags: int | None
    last_cycle: Cycle | None
    active_calibration: ActiveCalibrationRef | None
    relative_orientation: RelativeOrientationStatus | None = Field(
        default=None,
        description="the loaded calibration's update on its reference pair (null without a "
        "daemon, before a calibration is loaded, or with the update switched off)",
    )

    @classmethod
    def build(
        cls,
        name: str,
        runtime: ViewRuntime | None,
        last_cycle: models.Cycle | None,
        active: models.Calibration | None,
    ) -> ViewStatus:
        """The status of a view from the daemon's runtime record and its rows."""
        return cls.from_parts(
            name,
            runtime,
            None if last_cycle is None else Cycle.from_row(last_cycle),
            None if active is None else ActiveCalibrationRef.from_row(active),
        )

    @classmethod
    def from_parts(
        cls,
        name: str,
        runtime: ViewRuntime | None,
        last_cycle: Cycle | None,
        active: ActiveCalibrationRef | None,
    ) -> ViewStatus:
        """The status of a view from the daemon's runtime record and its rows' schemas."""
        return cls(
            name=name,
            enabled=None if runtime is None else runtime.enabled,
            interval_s=None if runtime is None else runtime.interval_s,
            running=None if runtime is None else runtime.running,
            next_run=None if runtime is None else runtime.next_run,
            pending_flags=None if runtime is None else runtime.pending_flags,
            last_cycle=last_cycle,
            active_calibration=active,
            relative_orientation=(
                None
                if runtime is None or runtime.relative_orientation is None
                else RelativeOrientationStatus(**runtime.relative_orientation)
            ),
        )


class DatabaseStatus(_Out):
    """Whether the database answered."""

    ok: bool
    detail: str | None = None  # why not, when it did not


class StoreAndForwardStatus(_Out):
    """Cycle reports waiting on disk for the database (storage.forward)."""

    queued: int
    bytes: int
    oldest_age_s: float | None
    dropped: int = Field(description="non-alarm reports dropped from a full spool (since start)")
    rejected: int = Field(description="unreadable or unappliable reports moved to rejected/")


class Status(_Out):
    """The tower's state: cameras, views with their last cycle and active calibration."""

    tower_id: str
    started_at: datetime
    monitor: bool = Field(description="whether a surveillance daemon is attached to this API")
    cameras: list[CameraStatus]
    views: list[ViewStatus]
    database: DatabaseStatus
    store_and_forward: StoreAndForwardStatus | None = None


# -- flags --------------------------------------------------------------------------------


class FlagRequest(BaseModel):
    """A point or box flagged in the left image of the view's capture (pixels, u right, v down)."""

    model_config = ConfigDict(extra="forbid")

    left: tuple[Pixel, Pixel] | None = Field(default=None, description="[u, v] of the point")
    box: tuple[Pixel, Pixel, Pixel, Pixel] | None = Field(
        default=None, description="[u0, v0, u1, v1]; its top centre is measured"
    )
    right: tuple[Pixel, Pixel] | None = Field(
        default=None, description="[u, v] of the same point in the right image, if known"
    )
    object_class: ObjectClass = "other"
    source: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_SOURCE_CHARS,
        pattern=r"^[A-Za-z0-9_.:@/+-]+$",
        description='who flagged it, e.g. "ml:yolo"; default "operator:<key name>"',
    )
    score: float | None = Field(default=None, ge=-1e6, le=1e6, allow_inf_nan=False)

    @field_validator("box")
    @classmethod
    def _box_is_ordered(
        cls, box: tuple[float, float, float, float] | None
    ) -> tuple[float, float, float, float] | None:
        if box is not None and not (box[0] < box[2] and box[1] < box[3]):
            raise ValueError("box must be [u0, v0, u1, v1] with u0 < u1 and v0 < v1")
        return box

    @model_validator(mode="after")
    def _point_or_box(self) -> FlagRequest:
        if (self.left is None) == (self.box is None):
            raise ValueError("give exactly one of 'left' and 'box'")
        return self


class FlagAccepted(_Out):
    """A flag queued for the view's next cycle."""

    view: str
    pending: int | None = Field(description="flags now waiting for the view's next cycle")


# -- calibrations -------------------------------------------------------------------------


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _side_residuals(side_doc: Any) -> dict[str, tuple[float, float]]:
    raw = side_doc.get("residuals_px") if isinstance(side_doc, dict) else None
    if not isinstance(raw, dict):
        return {}
    out: dict[str, tuple[float, float]] = {}
    for point_id, value in raw.items():
        if isinstance(value, list | tuple) and len(value) == 2:
            du, dv = _finite(value[0]), _finite(value[1])
            if du is not None and dv is not None:
                out[str(point_id)] = (du, dv)
    return out


def _focal_px(side_doc: Any) -> float | None:
    try:
        fx, fy = _finite(side_doc["K"][0][0]), _finite(side_doc["K"][1][1])
    except (KeyError, IndexError, TypeError):
        return None
    return None if fx is None or fy is None else 0.5 * (fx + fy)


class ResidualSummary(_Out):
    """Reprojection residuals of one camera over the survey markers (pixels)."""

    points: int
    rms_px: float | None
    max_px: float | None


class Calibration(_Out):
    """A stored calibration of a view, summarized from its document."""

    id: int
    view: str
    created: datetime
    method: str
    active: bool
    activated_at: datetime | None
    rms_px: dict[str, float | None] = Field(description="reprojection RMS per camera, pixels")
    focal_px: dict[str, float | None] = Field(description="mean focal length per camera, pixels")
    baseline_m: float | None
    outliers: list[str] = Field(description="ids of markers rejected or distrusted")
    residuals: dict[str, ResidualSummary]

    @classmethod
    def fields_from_row(cls, row: models.Calibration) -> dict[str, Any]:
        """The field values of a calibration row (tolerant of hand-written documents)."""
        doc = row.document if isinstance(row.document, dict) else {}
        rms: dict[str, float | None] = {}
        focal: dict[str, float | None] = {}
        residuals: dict[str, ResidualSummary] = {}
        for side in SIDES:
            side_doc = doc.get(side)
            per_point = _side_residuals(side_doc)
            norms = [math.hypot(du, dv) for du, dv in per_point.values()]
            side_rms = _finite(side_doc.get("rms_px")) if isinstance(side_doc, dict) else None
            if side_rms is None and norms:
                side_rms = math.sqrt(sum(n * n for n in norms) / len(norms))
            rms[side] = side_rms
            focal[side] = _focal_px(side_doc)
            residuals[side] = ResidualSummary(
                points=len(norms), rms_px=side_rms, max_px=max(norms) if norms else None
            )
        outliers = doc.get("outliers")
        return {
            "id": row.id,
            "view": row.view,
            "created": row.created,
            "method": row.method,
            "active": row.active,
            "activated_at": row.activated_at,
            "rms_px": rms,
            "focal_px": focal,
            "baseline_m": _finite(doc.get("baseline_m")),
            "outliers": [str(o) for o in outliers] if isinstance(outliers, list) else [],
            "residuals": residuals,
        }

    @classmethod
    def from_row(cls, row: models.Calibration) -> Calibration:
        """The summary model of a calibration row."""
        return cls.model_validate(cls.fields_from_row(row))


class CalibrationUploaded(Calibration):
    """A new (inactive) calibration with each marker's residual [du, dv] per camera, pixels."""

    residuals_px: dict[str, dict[str, tuple[float, float]]]

    @classmethod
    def from_row(cls, row: models.Calibration) -> CalibrationUploaded:
        """The upload answer of a calibration row."""
        fields = cls.fields_from_row(row)
        doc = row.document if isinstance(row.document, dict) else {}
        fields["residuals_px"] = {side: _side_residuals(doc.get(side)) for side in SIDES}
        return cls.model_validate(fields)


class CalibrationDetail(CalibrationUploaded):
    """A calibration with its document, PTZ poses and reference frames (paths under data_dir)."""

    ptz_poses: dict[str, Any] | None
    reference_frames: dict[str, str | None]
    document: dict[str, Any]

    @classmethod
    def from_row(cls, row: models.Calibration) -> CalibrationDetail:
        """The detail model of a calibration row."""
        fields = CalibrationUploaded.from_row(row).model_dump()
        fields["ptz_poses"] = row.ptz_poses
        fields["reference_frames"] = {
            "left": row.reference_left_path,
            "right": row.reference_right_path,
        }
        fields["document"] = row.document
        return cls.model_validate(fields)


class CalibrationList(_Out):
    """Calibrations, newest first."""

    items: list[Calibration]
