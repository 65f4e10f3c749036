"""Calibration service functions: store (inactive), list, activate (one active per view).

The calibration document is the calibration file JSON (``towerwatch.calibration/1``).
Activation records the PTZ poses and the reference frames (paths relative to data_dir) the
calibration belongs to. Uploads and activations write audit rows in the same transaction.
The functions flush but never commit: the caller owns the transaction.
"""

from __future__ import annotations

import logging
import math
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from towerwatch.storage.audit import check_aware, check_json, check_who, record_audit
from towerwatch.storage.models import Calibration
from towerwatch.storage.retention import relative_data_path

logger = logging.getLogger(__name__)

MAX_VIEW = 64
MAX_METHOD = 32


class CalibrationNotFound(LookupError):
    """No calibration has the given id."""


def add_calibration(
    session: Session,
    view: str,
    document: dict[str, Any],
    method: str,
    rms_px: float | None,
    who: str,
    at: datetime,
) -> Calibration:
    """Store a calibration document of a view, inactive; audit row "calibration.upload"."""
    if not view or len(view) > MAX_VIEW:
        raise ValueError(f"view must have 1 to {MAX_VIEW} characters, got {view!r}")
    if not method or len(method) > MAX_METHOD:
        raise ValueError(f"method must have 1 to {MAX_METHOD} characters, got {method!r}")
    if not isinstance(document, dict):
        raise ValueError(
            f"calibration document must be a JSON object, got {type(document).__name__}"
        )
    check_json(document, "calibration document")
    if rms_px is not None and not (math.isfinite(rms_px) and rms_px >= 0):
        raise ValueError(f"rms_px must be finite and >= 0, got {rms_px!r}")
    check_aware(at, "upload time")
    check_who(who)  # before the row is added: no upload without its audit row
    row = Calibration(
        view=view,
        created=at,
        method=method,
        rms_px=None if rms_px is None else float(rms_px),
        document=document,
        active=False,
    )
    session.add(row)
    session.flush()
    record_audit(
        session,
        who,
        "calibration.upload",
        f"calibration:{row.id}",
        {"view": view, "method": method, "rms_px": row.rms_px},
        at=at,
    )
    logger.info("view %s: calibration %d (%s) stored inactive by %s", view, row.id, method, who)
    return row


def list_calibrations(session: Session, view: str | None = None) -> list[Calibration]:
    """Calibrations newest first (created, then id), optionally of one view."""
    stmt = select(Calibration)
    if view is not None:
        stmt = stmt.where(Calibration.view == view)
    stmt = stmt.order_by(Calibration.created.desc(), Calibration.id.desc())
    return list(session.scalars(stmt))


def get_calibration(session: Session, calibration_id: int) -> Calibration | None:
    """The calibration with that id, or None."""
    return session.get(Calibration, calibration_id)


def get_active_calibration(session: Session, view: str) -> Calibration | None:
    """The view's active calibration, or None."""
    stmt = select(Calibration).where(Calibration.view == view, Calibration.active.is_(True))
    return session.scalars(stmt).one_or_none()


def active_calibrations(session: Session) -> dict[str, Calibration]:
    """Every view's active calibration (one query)."""
    stmt = select(Calibration).where(Calibration.active.is_(True))
    return {row.view: row for row in session.scalars(stmt)}


def activate_calibration(
    session: Session,
    calibration_id: int,
    *,
    ptz_poses: dict[str, Any],
    reference_left_path: str,
    reference_right_path: str,
    who: str,
    at: datetime,
    forced_over_alarms: int = 0,
) -> Calibration:
    """Make a calibration its view's active one (the previous one is deactivated first);
    audit row "calibration.activate" (with `forced_over_alarms`, the active clearance alarms
    an admin activated over, when there were any)."""
    left = relative_data_path(reference_left_path, "reference_left_path")
    right = relative_data_path(reference_right_path, "reference_right_path")
    if not isinstance(ptz_poses, dict):
        raise ValueError(f"ptz_poses must be a JSON object, got {type(ptz_poses).__name__}")
    check_json(ptz_poses, "ptz_poses")
    check_aware(at, "activation time")
    check_who(who)
    target = session.get(Calibration, calibration_id)
    if target is None:
        raise CalibrationNotFound(calibration_id)
    view = target.view
    # Lock the view's calibrations so concurrent activations run one after the other; the
    # re-read sees the winner's commit (PostgreSQL re-checks locked rows).
    rows = session.scalars(
        select(Calibration)
        .where(Calibration.view == view)
        .order_by(Calibration.id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    previous = [row for row in rows if row.active and row.id != calibration_id]
    for row in previous:
        row.active = False
    # The partial unique index (one active per view) is checked per statement: the old one
    # must be written inactive before the new one is written active.
    session.flush()
    target.active = True
    target.activated_at = at
    target.ptz_poses = ptz_poses
    target.reference_left_path = left
    target.reference_right_path = right
    session.flush()
    record_audit(
        session,
        who,
        "calibration.activate",
        f"calibration:{calibration_id}",
        {
            "view": view,
            "previous": [row.id for row in previous],
            "reference_left_path": left,
            "reference_right_path": right,
            **({"forced_over_alarms": forced_over_alarms} if forced_over_alarms else {}),
        },
        at=at,
    )
    logger.info(
        "view %s: calibration %d activated by %s (was %s)",
        view,
        calibration_id,
        who,
        ",".join(str(row.id) for row in previous) or "none",
    )
    return target


REFERENCE_DIR = "calibrations"


def reference_path(calibration_id: int, side: str) -> str:
    """Where a calibration's reference frame lives, relative to data_dir.

    >>> reference_path(12, "left")
    'calibrations/cal-12.left.png'
    """
    return f"{REFERENCE_DIR}/cal-{calibration_id}.{side}.png"
