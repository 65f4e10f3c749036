"""Recalibration as the admin API does it: upload a survey, then activate with fresh references.

Propose (optional): the cameras' current frames, their pole markers found and associated
with the surveyed ids, answered as a survey to review. Upload: parse and calibrate the
survey (CPU work, seconds at most), store the calibration document inactive. Activate: the
daemon captures the frames and PTZ poses of both cameras where they stand, the frames become
PNG files under data_dir, the calibration becomes the view's active one, and the daemon
drops its cached copy. A failure at any step leaves the previously active calibration active.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from towerwatch.fileio import write_atomic
from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.formats.survey_file import survey_from_dict
from towerwatch.formats.survey_proposal import points_from_markers, survey_document
from towerwatch.geometry.calibrate import CalibrateOptions, Method, calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import GeometryError, InputError, one_line
from towerwatch.monitoring.service import MonitorError, MonitorService, ReferenceCapture
from towerwatch.storage.alarms import open_clearance_positions
from towerwatch.storage.audit import record_audit
from towerwatch.storage.calibrations import (
    CalibrationNotFound,
    activate_calibration,
    add_calibration,
    get_active_calibration,
    get_calibration,
    reference_path,
)
from towerwatch.storage.models import Calibration, utcnow
from towerwatch.vision.markers import propose_survey

logger = logging.getLogger(__name__)

SIDES = ("left", "right")


class SurveyRejected(ValueError):
    """The survey cannot be calibrated; the message is the one-line reason."""


class ActivationFailed(RuntimeError):
    """The reference frames could not be kept (unusable images, disk write failed)."""


class CalibrationUnusable(ValueError):
    """The stored calibration cannot serve the cameras as they are (bad document, frame size)."""


class CorridorNotClear(RuntimeError):
    """The view has active clearance alarms: reference frames taken now would hide the object.

    The references are the clear corridor the detectors compare with; an object in them
    stops being seen, and its alarm would resolve by itself after a few clear cycles.
    """


def calibrate_upload(document: Any, method: Method, regulate_focal: bool) -> StereoCalibration:
    """Parse and calibrate a survey document (GCS); SurveyRejected with the reason if it can't."""
    try:
        survey = survey_from_dict(document)
        options = CalibrateOptions(method=method, regulate_focal=regulate_focal)
        return calibrate_survey(survey, options)
    except GeometryError as exc:
        raise SurveyRejected(one_line(str(exc))) from exc
    except (np.linalg.LinAlgError, cv2.error) as exc:
        # Degenerate input the geometry checks let through (e.g. a zero lab K): still the
        # survey's fault, so a 422, but logged so the missing check gets added.
        logger.warning("survey passed validation but failed in %s: %s", type(exc).__name__, exc)
        raise SurveyRejected(one_line(f"calibration failed: {exc}", 300)) from exc


def store_upload(
    session: Session, view: str, cal: StereoCalibration, who: str, at: datetime
) -> Calibration:
    """Store a calibration inactive; its rms_px column is the worse camera's RMS (pixels)."""
    rms = [value for value in cal.rms_px().values() if value is not None]
    return add_calibration(
        session,
        view,
        document=calibration_to_dict(cal),
        method=cal.method,
        rms_px=max(rms) if rms else None,
        who=who,
        at=at,
    )


def _png(image: Any, side: str) -> bytes:
    if (
        not isinstance(image, np.ndarray)
        or image.dtype != np.uint8
        or image.ndim not in (2, 3)
        or image.size == 0
        or (image.ndim == 3 and image.shape[2] not in (1, 3, 4))
    ):
        raise ActivationFailed(f"the {side} reference capture is not an 8-bit image")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ActivationFailed(f"the {side} reference frame could not be encoded as PNG")
    return encoded.tobytes()


def _check_size(image: NDArray[np.uint8], side: str, cal: StereoCalibration, cal_id: int) -> None:
    width, height = cal.image_size
    if image.shape[:2] != (height, width):
        raise CalibrationUnusable(
            f"the {side} camera delivers {image.shape[1]}x{image.shape[0]} frames; "
            f"calibration {cal_id} is for {width}x{height}"
        )


def write_reference_frames(
    data_dir: Path, calibration_id: int, cal: StereoCalibration, capture: ReferenceCapture
) -> dict[str, str]:
    """Write both captured frames as PNG (atomically); their paths relative to data_dir.

    ActivationFailed if a frame is not an image or cannot be written; CalibrationUnusable if
    its size is not the calibration's.
    """
    encoded: dict[str, bytes] = {}
    for side in SIDES:
        image = capture.images.get(side)
        encoded[side] = _png(image, side)
        _check_size(image, side, cal, calibration_id)  # type: ignore[arg-type]
    paths: dict[str, str] = {}
    for side in SIDES:
        paths[side] = reference_path(calibration_id, side)
        try:
            write_atomic(data_dir / paths[side], encoded[side])
        except OSError as exc:
            raise ActivationFailed(
                f"cannot write the {side} reference frame: {exc.strerror or exc}"
            ) from exc
    return paths


def activate_with_references(
    session: Session,
    monitor: MonitorService,
    data_dir: Path,
    calibration_id: int,
    who: str,
    force: bool = False,
) -> Calibration:
    """Capture references, store them, activate the calibration, tell the daemon.

    Raises CalibrationNotFound, CalibrationUnusable, CorridorNotClear (unless `force`), the
    monitor's UnknownView / CycleBusy / CaptureFailed, or ActivationFailed; in each case
    nothing is activated. Commits the
    session twice: before blocking on the cameras (so the request holds no database lock
    meanwhile), and after the activation (so the daemon reloads the new calibration, not
    the old one).
    """
    row = get_calibration(session, calibration_id)
    if row is None:
        raise CalibrationNotFound(calibration_id)
    try:
        cal = calibration_from_dict(row.document)
    except GeometryError as exc:
        raise CalibrationUnusable(f"calibration {calibration_id}: {exc}") from exc
    view = row.view
    open_alarms = open_clearance_positions(session, view)
    if open_alarms and not force:
        raise CorridorNotClear(
            f"view {view} has {len(open_alarms)} active clearance alarm(s): reference frames "
            "taken now would hide the object from the detectors; clear the corridor (or "
            "resolve the alarms) first, or pass force=true"
        )
    session.commit()
    capture = monitor.capture_reference(view)
    paths = write_reference_frames(data_dir, calibration_id, cal, capture)
    activated = activate_calibration(
        session,
        calibration_id,
        ptz_poses=capture.ptz_poses,
        reference_left_path=paths["left"],
        reference_right_path=paths["right"],
        who=who,
        at=utcnow(),
        forced_over_alarms=len(open_alarms),
    )
    session.commit()
    try:
        monitor.calibration_changed(view)
    except MonitorError as exc:  # the activation is committed: report it, not this
        logger.error("view %s: daemon not told of calibration %d: %s", view, calibration_id, exc)
    if open_alarms:
        logger.warning(
            "view %s: calibration %d activated by %s with force despite %d active clearance "
            "alarm(s)",
            view,
            calibration_id,
            who,
            len(open_alarms),
        )
    logger.info("view %s: calibration %d active, references in %s", view, calibration_id, paths)
    return activated


class ProposalRefused(ValueError):
    """The markers could not be found or associated with confidence; the message says why."""


def _nominal_from_document(document: Any) -> StereoCalibration:
    """A nominal calibration document parsed; ProposalRefused when it cannot serve."""
    try:
        nominal = calibration_from_dict(document)
    except GeometryError as exc:
        raise ProposalRefused(f"nominal: {one_line(str(exc))}") from None
    if nominal.frame != "gcs":
        raise ProposalRefused("nominal: the cameras must be in GCS, not the left camera's frame")
    return nominal


class NoNominalCameras(LookupError):
    """A proposal needs approximate cameras: given in the request, or the active calibration."""


def propose_from_cameras(
    session: Session,
    monitor: MonitorService,
    view: str,
    markers: Any,
    nominal_document: Any | None,
    who: str,
) -> dict[str, Any]:
    """The cameras' current frames, their pole markers found and associated with the surveyed
    ids: a survey for staff to review and upload (nothing is stored but an audit row).

    Nominal cameras: `nominal_document` (towerwatch.calibration/1 in GCS), else the view's
    active calibration, else the cameras' configured mounts at the PTZ poses of the capture
    (a first calibration). Raises NoNominalCameras, ProposalRefused, and the monitor's
    UnknownView / CycleBusy / CaptureFailed.
    """
    try:
        points, given = points_from_markers(markers)
    except InputError as exc:
        raise ProposalRefused(f"markers: {exc}") from None
    if nominal_document is None:
        active = get_active_calibration(session, view)
        nominal_document = active.document if active is not None else None
    nominal = None if nominal_document is None else _nominal_from_document(nominal_document)
    session.commit()  # hold no database lock while the cameras deliver and markers are found
    capture = monitor.capture_reference(view)
    if nominal is None:
        try:
            nominal = monitor.nominal_cameras(capture)
        except ValueError as exc:  # e.g. a zoom reading below 1
            raise ProposalRefused(f"nominal from the cameras' mounts: {exc}") from None
        if nominal is None:
            raise NoNominalCameras(
                f"view {view} has no active calibration and the cameras no configured mount: "
                "give the cameras' approximate calibration as 'nominal', or their mounts "
                "([cameras.left.mount], [cameras.right.mount])"
            )
    try:
        result = propose_survey(
            capture.images["left"],
            capture.images["right"],
            points,
            nominal.left,
            nominal.right,
            nominal.image_size,
        )
    except InputError as exc:  # blank frames, wrong size, markers that do not line up
        raise ProposalRefused(one_line(str(exc))) from None
    if given is not None and given.intrinsics:
        result = replace(result, survey=replace(result.survey, intrinsics=given.intrinsics))
    document = survey_document(
        result,
        {"left": "live capture", "right": "live capture"},
        "POST /admin/calibrations/proposals",
    )
    found = {side: a.found() for side, a in result.associations.items()}
    record_audit(
        session,
        who,
        "calibration.propose",
        f"view:{view}",
        {"found": found, "unresolved": len(result.unresolved), "ptz_poses": capture.ptz_poses},
    )
    logger.info("view %s: survey proposed for %s: found %s", view, who, found)
    return {
        "view": view,
        "found": found,
        "unresolved": document["unresolved"],
        "centroid_sigma_px": result.centroid_sigma_px,
        "ptz_poses": capture.ptz_poses,
        "survey": document,
    }
