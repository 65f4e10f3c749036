"""Cycle service functions: start, finish (once), measurements, crash recovery, listing.

A cycle row is written twice: :func:`start_cycle` opens it ("running") and
:func:`finish_cycle` closes it with everything the cycle recorded ("done", or "interrupted").
A cycle that is not running cannot be finished again. At daemon start,
:func:`mark_interrupted` closes the cycles a crash or SIGKILL left running.

The functions flush but never commit: the caller owns the transaction.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from towerwatch.storage.audit import check_aware, check_json
from towerwatch.storage.models import Cycle, Measurement
from towerwatch.storage.retention import relative_data_path

logger = logging.getLogger(__name__)

CYCLE_OUTCOMES = ("clear", "alarm", "device_fault", "not_measured", "interrupted")
CYCLE_TRIGGERS = ("schedule", "manual", "api")
MAX_PAGE = 500
MAX_VIEW = 64


class CycleNotFound(LookupError):
    """No cycle has the given id."""


@dataclass(frozen=True)
class CycleRecord:
    """What a finished cycle writes (times aware UTC, skew in seconds, residual in pixels)."""

    finished: datetime
    outcome: str
    fault: str | None
    capture_left_at: datetime | None
    capture_right_at: datetime | None
    skew_s: float | None
    ptz_poses: dict[str, Any] | None
    registration_residual_px: float | None
    stage_timings_s: dict[str, float] = field(default_factory=dict)
    snapshot_path: str | None = None  # relative to the tower's data_dir
    detections: int = 0
    # Burst pre-processing per side: {frames, used, refused: [{index, reason}], moved, note};
    # None when the view's pre-processing is off (or never ran).
    preprocess: dict[str, Any] | None = None


@dataclass(frozen=True)
class MeasurementRecord:
    """One measured point of a cycle, GCS metres (z up); sigmas are 1-sigma."""

    measured_at: datetime
    X_gcs: tuple[float, float, float]
    sigma_gcs_m: tuple[float, float, float]
    height_m: float
    clearance_m: float | None
    clearance_sigma_m: float | None
    clearance_vertical_m: float | None
    clearance_vertical_sigma_m: float | None
    clearance_horizontal_m: float | None
    clearance_horizontal_sigma_m: float | None
    conductor: str | None
    object_class: str | None
    source: str | None = None  # detector name ("baseline", "flagged", ...)


def _finite(value: float, what: str) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return number


def _finite_or_none(value: float | None, what: str) -> float | None:
    return None if value is None else _finite(value, what)


def _sigma_or_none(value: float | None, what: str) -> float | None:
    sigma = _finite_or_none(value, what)
    if sigma is not None and sigma < 0:
        raise ValueError(f"{what} must be >= 0, got {value!r}")
    return sigma


def _check_limit(limit: int) -> None:
    if not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit must be in [1, {MAX_PAGE}], got {limit}")


def start_cycle(
    session: Session,
    view: str,
    calibration_id: int | None,
    started: datetime,
    trigger: str = "schedule",
) -> Cycle:
    """Open a cycle of a view in state "running"; flushed, so it has its id."""
    if not view or len(view) > MAX_VIEW:
        raise ValueError(f"view must have 1 to {MAX_VIEW} characters, got {view!r}")
    if trigger not in CYCLE_TRIGGERS:
        raise ValueError(f"unknown cycle trigger {trigger!r} (use one of {CYCLE_TRIGGERS})")
    check_aware(started, "cycle start")
    cycle = Cycle(
        view=view,
        calibration_id=calibration_id,
        started=started,
        state="running",
        trigger=trigger,
        detections=0,
    )
    session.add(cycle)
    session.flush()
    logger.debug("view %s: cycle %d started (%s)", view, cycle.id, trigger)
    return cycle


def _check_record(record: CycleRecord) -> dict[str, Any]:
    """The validated column values of a record; ValueError naming the bad field."""
    if record.outcome not in CYCLE_OUTCOMES:
        raise ValueError(f"unknown cycle outcome {record.outcome!r} (use one of {CYCLE_OUTCOMES})")
    check_aware(record.finished, "finished")
    for name in ("capture_left_at", "capture_right_at"):
        stamp = getattr(record, name)
        if stamp is not None:
            check_aware(stamp, name)
    if record.ptz_poses is not None:
        check_json(record.ptz_poses, "ptz_poses")
    if record.preprocess is not None:
        check_json(record.preprocess, "preprocess")
    timings = {
        str(stage): _finite(seconds, f"stage_timings_s[{stage!r}]")
        for stage, seconds in record.stage_timings_s.items()
    }
    if isinstance(record.detections, bool) or int(record.detections) != record.detections:
        raise ValueError(f"detections must be an integer, got {record.detections!r}")
    if record.detections < 0:
        raise ValueError(f"detections must be >= 0, got {record.detections}")
    snapshot = record.snapshot_path
    return {
        "finished": record.finished,
        "outcome": record.outcome,
        "fault": record.fault,
        "capture_left_at": record.capture_left_at,
        "capture_right_at": record.capture_right_at,
        "skew_s": _finite_or_none(record.skew_s, "skew_s"),
        "ptz_poses": record.ptz_poses,
        "registration_residual_px": _sigma_or_none(
            record.registration_residual_px, "registration_residual_px"
        ),
        "stage_timings_s": timings,
        "snapshot_path": None if snapshot is None else relative_data_path(snapshot, "snapshot"),
        "detections": int(record.detections),
        "preprocess": record.preprocess,
    }


def finish_cycle(session: Session, cycle_id: int, record: CycleRecord) -> Cycle:
    """Close a running cycle with its record: state "done" ("interrupted" for that outcome)."""
    values = _check_record(record)
    cycle = session.get(Cycle, cycle_id, with_for_update=True, populate_existing=True)
    if cycle is None:
        raise CycleNotFound(cycle_id)
    if cycle.state != "running":
        raise ValueError(f"cycle {cycle_id} is {cycle.state}, not running: it is written once")
    if record.finished < cycle.started:
        # Kept, not refused: a clock step (NTP after boot) must not lose the cycle's record.
        logger.warning(
            "view %s: cycle %d finished %s before it started %s (clock step?)",
            cycle.view,
            cycle_id,
            record.finished.isoformat(),
            cycle.started.isoformat(),
        )
    for name, value in values.items():
        setattr(cycle, name, value)
    cycle.state = "interrupted" if record.outcome == "interrupted" else "done"
    session.flush()
    logger.debug("view %s: cycle %d finished: %s", cycle.view, cycle_id, record.outcome)
    return cycle


def add_measurement(session: Session, cycle_id: int, m: MeasurementRecord) -> Measurement:
    """Add one measured point to a cycle; flushed, so it has its id (for the alarm link)."""
    if session.get(Cycle, cycle_id) is None:
        raise CycleNotFound(cycle_id)
    check_aware(m.measured_at, "measured_at")
    if len(m.X_gcs) != 3 or len(m.sigma_gcs_m) != 3:
        raise ValueError("X_gcs and sigma_gcs_m must have 3 components (x, y, z)")
    x, y, z = (_finite(c, "X_gcs") for c in m.X_gcs)
    sx, sy, sz = (_sigma_or_none(s, "sigma_gcs_m") for s in m.sigma_gcs_m)
    row = Measurement(
        cycle_id=cycle_id,
        measured_at=m.measured_at,
        x_gcs=x,
        y_gcs=y,
        z_gcs=z,
        sigma_x_m=sx,
        sigma_y_m=sy,
        sigma_z_m=sz,
        height_m=_finite(m.height_m, "height_m"),
        clearance_m=_finite_or_none(m.clearance_m, "clearance_m"),
        clearance_sigma_m=_sigma_or_none(m.clearance_sigma_m, "clearance_sigma_m"),
        clearance_vertical_m=_finite_or_none(m.clearance_vertical_m, "clearance_vertical_m"),
        clearance_vertical_sigma_m=_sigma_or_none(
            m.clearance_vertical_sigma_m, "clearance_vertical_sigma_m"
        ),
        clearance_horizontal_m=_finite_or_none(m.clearance_horizontal_m, "clearance_horizontal_m"),
        clearance_horizontal_sigma_m=_sigma_or_none(
            m.clearance_horizontal_sigma_m, "clearance_horizontal_sigma_m"
        ),
        conductor=m.conductor,
        object_class=m.object_class,
        source=m.source,
    )
    session.add(row)
    session.flush()
    return row


def mark_interrupted(session: Session, at: datetime) -> int:
    """Close every "running" cycle as "interrupted" at `at` (daemon start); how many."""
    check_aware(at, "interruption time")
    # Row by row through the ORM (a handful, one per view): objects already in the session
    # see the change, which a bulk UPDATE would not refresh for freshly inserted rows.
    running = session.scalars(
        select(Cycle)
        .where(Cycle.state == "running")
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    for cycle in running:
        cycle.state = "interrupted"
        cycle.outcome = "interrupted"
        cycle.finished = at
    session.flush()
    count = len(running)
    if count:
        logger.warning("%d cycle(s) left running by the previous run marked interrupted", count)
    return count


def _load_measurements(session: Session, cycles: Iterable[Cycle]) -> None:
    """Load each cycle's measurements, oldest first, in one query."""
    by_id: dict[int, list[Measurement]] = {cycle.id: [] for cycle in cycles}
    if not by_id:
        return
    stmt = (
        select(Measurement)
        .where(Measurement.cycle_id.in_(list(by_id)))
        .order_by(Measurement.cycle_id, Measurement.id)
    )
    for row in session.scalars(stmt):
        by_id[row.cycle_id].append(row)
    for cycle in cycles:
        set_committed_value(cycle, "measurements", by_id[cycle.id])


def list_cycles(
    session: Session,
    view: str | None = None,
    limit: int = 50,
    before_id: int | None = None,
    *,
    with_measurements: bool = False,
) -> list[Cycle]:
    """Cycles newest first (by id), optionally of one view, continuing below before_id."""
    _check_limit(limit)
    stmt = select(Cycle)
    if view is not None:
        stmt = stmt.where(Cycle.view == view)
    if before_id is not None:
        stmt = stmt.where(Cycle.id < before_id)
    cycles = list(session.scalars(stmt.order_by(Cycle.id.desc()).limit(limit)))
    if with_measurements:
        _load_measurements(session, cycles)
    return cycles


def get_cycle(session: Session, cycle_id: int) -> Cycle | None:
    """The cycle with its measurements (oldest first) loaded, or None."""
    cycle = session.get(Cycle, cycle_id)
    if cycle is not None:
        _load_measurements(session, [cycle])
    return cycle


def last_cycle_per_view(session: Session, *, finished_only: bool = False) -> dict[str, Cycle]:
    """The newest cycle of each view (one query); finished_only skips running ones."""
    newest = select(func.max(Cycle.id)).group_by(Cycle.view)
    if finished_only:
        newest = newest.where(Cycle.state != "running")
    stmt = select(Cycle).where(Cycle.id.in_(newest.scalar_subquery()))
    return {cycle.view: cycle for cycle in session.scalars(stmt)}
