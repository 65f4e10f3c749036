"""Admin routes: upload a survey (calibrate, store inactive), activate a calibration with
fresh reference frames, run a cycle now."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Path, Query, status

from towerwatch.api.deps import (
    AdminKey,
    DataDirDep,
    MonitorDep,
    OptionalMonitorDep,
    SessionDep,
    input_error,
)
from towerwatch.api.recalibration import (
    ActivationFailed,
    CalibrationUnusable,
    CorridorNotClear,
    NoNominalCameras,
    ProposalRefused,
    SurveyRejected,
    activate_with_references,
    calibrate_upload,
    propose_from_cameras,
    store_upload,
)
from towerwatch.api.schemas import (
    MAX_ROW_ID,
    VIEW_NAME_PATTERN,
    CalibrationDetail,
    CalibrationMethod,
    CalibrationUploaded,
    CycleDetail,
    CycleRunRequest,
)
from towerwatch.formats.conductor_marks import parse_marks
from towerwatch.geometry.errors import InputError
from towerwatch.monitoring.service import (
    CaptureFailed,
    CycleBusy,
    MonitorError,
    MonitorService,
    NotAtPresets,
    NotCalibrated,
    UnknownConductor,
    UnknownView,
)
from towerwatch.storage.audit import record_audit
from towerwatch.storage.calibrations import CalibrationNotFound
from towerwatch.storage.cycles import get_cycle
from towerwatch.storage.models import utcnow

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/admin", tags=["admin"])

CalibrationId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="calibration id")]
_NO_DAEMON: dict[int | str, dict[str, Any]] = {
    503: {"description": "no daemon attached, or the cameras could not deliver"}
}
SURVEY_BODY = Body(
    description="A survey file (towerwatch.survey/1): image_size and the pole markers' GCS "
    "positions with their pixels in each image.",
    examples=[
        {
            "format": "towerwatch.survey/1",
            "image_size": [1920, 1080],
            "points": [
                {
                    "id": "P11.1",
                    "pole": "P11",
                    "xyz": [-10.0, 75.0, 1.0],
                    "left": [812.4, 533.1],
                    "right": [640.2, 531.9],
                }
            ],
        }
    ],
)


BUSY_RETRY_S = 5  # a scheduled cycle holds the view for seconds: ask the caller back then


def _busy(exc: CycleBusy) -> HTTPException:
    """409 for a view in a cycle or a reference capture, with when to try again."""
    return HTTPException(
        status.HTTP_409_CONFLICT, str(exc) or "view busy", {"Retry-After": str(BUSY_RETRY_S)}
    )


@contextmanager
def _daemon_answers(view: str) -> Iterator[None]:
    """The daemon's refusals of a view request as HTTP: unknown view 404, busy 409, else 503."""
    try:
        yield
    except UnknownView as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no view {view}") from exc
    except CycleBusy as exc:
        raise _busy(exc) from exc
    except MonitorError as exc:  # CaptureFailed among them: the cameras could not deliver
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc


def _upload_view(view: str | None, monitor: MonitorService | None) -> str:
    """The view an upload is for: given, or the daemon's only view; 422 otherwise."""
    if monitor is None:
        if view is None:
            raise input_error(("query", "view"), "view is required (no daemon attached)")
        return view
    names = monitor.view_names()
    if view is None:
        if len(names) == 1:
            return names[0]
        raise input_error(("query", "view"), f"view is required: the daemon has {len(names)} views")
    if view not in names:
        known = ", ".join(names) or "none"
        raise input_error(("query", "view"), f"unknown view (configured: {known})", view)
    return view


@router.post(
    "/calibrations",
    status_code=status.HTTP_201_CREATED,
    summary="Calibrate a survey and store the result inactive",
    responses={422: {"description": "the survey cannot be calibrated; detail says why"}},
)
def upload_calibration_route(
    key: AdminKey,
    session: SessionDep,
    monitor: OptionalMonitorDep,
    survey: Annotated[dict[str, Any], SURVEY_BODY],
    view: Annotated[
        str | None,
        Query(pattern=VIEW_NAME_PATTERN, description="required unless the daemon has one view"),
    ] = None,
    method: CalibrationMethod = "resection",
    regulate_focal: Annotated[
        bool, Query(description="the paper's focal-length regulation loop")
    ] = False,
) -> CalibrationUploaded:
    """The new calibration (inactive) with its residuals; 422 with the reason if it fails.

    Nothing is stored when the survey cannot calibrate; the active calibration never changes
    here (activate it with POST /admin/calibrations/{id}/activate).
    """
    target_view = _upload_view(view, monitor)
    session.commit()  # end the key lookup's transaction: hold no lock during CPU work
    try:
        cal = calibrate_upload(survey, method, regulate_focal)
    except SurveyRejected as exc:
        logger.info("view %s: survey upload by %s rejected: %s", target_view, key.name, exc)
        raise input_error(("body",), str(exc)) from exc
    row = store_upload(session, target_view, cal, who=key.name, at=utcnow())
    return CalibrationUploaded.from_row(row)


PROPOSAL_BODY = Body(
    description='The surveyed markers to look for, {"points": [{"id", "pole", "xyz"}]} (or a '
    'survey file, whose pixels are ignored), and optionally "nominal": the cameras\' '
    "approximate calibration (towerwatch.calibration/1, GCS); without it the view's active "
    "calibration is the nominal.",
    examples=[{"points": [{"id": "P11.1", "pole": "P11", "xyz": [-10.0, 75.0, 1.0]}]}],
)


@router.post(
    "/calibrations/proposals",
    summary="Find the surveyed pole markers in the cameras' current frames (a survey to review)",
    responses={
        404: {"description": "no view has this name"},
        409: {
            "description": "the view is busy, there are no nominal cameras, or a dome does "
            "not stand at the view's preset"
        },
        422: {"description": "the markers cannot be found or associated; detail says why"},
        **_NO_DAEMON,
    },
)
def propose_survey_route(
    key: AdminKey,
    session: SessionDep,
    monitor: MonitorDep,
    body: Annotated[dict[str, Any], PROPOSAL_BODY],
    view: Annotated[
        str | None,
        Query(pattern=VIEW_NAME_PATTERN, description="required unless the daemon has one view"),
    ] = None,
) -> dict[str, Any]:
    """The frames where the domes stand (they are not moved), their markers found with
    subpixel centres and associated with the surveyed ids; markers it cannot tell apart are
    `null` and listed in `unresolved` with the reason. Nothing is stored: review the survey,
    then upload it with POST /admin/calibrations. Audited as "calibration.propose"."""
    target_view = _upload_view(view, monitor)
    nominal = body.get("nominal")
    markers = {k: v for k, v in body.items() if k != "nominal"}
    with _daemon_answers(target_view):
        try:
            return propose_from_cameras(session, monitor, target_view, markers, nominal, key.name)
        except ProposalRefused as exc:
            raise input_error(("body",), str(exc)) from exc
        except (NoNominalCameras, NotAtPresets) as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.post(
    "/calibrations/{calibration_id}/activate",
    summary="Capture reference frames and make the calibration its view's active one",
    responses={
        404: {"description": "no calibration has this id"},
        409: {
            "description": "the view is busy or not configured, it has active clearance "
            "alarms (see force), the calibration document is unusable, the cameras' frame "
            "size is not the calibration's, or a dome does not stand at the view's preset"
        },
        **_NO_DAEMON,
    },
)
def activate_calibration_route(
    key: AdminKey,
    session: SessionDep,
    monitor: MonitorDep,
    data_dir: DataDirDep,
    calibration_id: CalibrationId,
    force: Annotated[
        bool,
        Query(
            description="activate even though the view has active clearance alarms (the "
            "object then becomes part of the reference frames and stops being detected)"
        ),
    ] = False,
) -> CalibrationDetail:
    """Record the cameras' current frames and PTZ poses with the calibration, activate it.

    The cameras are not moved: point them at the view's presets first. The corridor must be
    clear: with active clearance alarms the answer is 409 unless `force`. On any failure the
    previously active calibration stays active.
    """
    if data_dir is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no data directory configured")
    try:
        row = activate_with_references(
            session, monitor, data_dir, calibration_id, key.name, force=force
        )
    except CalibrationNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no calibration {calibration_id}") from exc
    except UnknownView as exc:
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"the daemon has no view of calibration {calibration_id}"
        ) from exc
    except (CalibrationUnusable, CorridorNotClear, NotAtPresets) as exc:
        logger.warning("calibration %d not activated: %s", calibration_id, exc)
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except CycleBusy as exc:
        raise _busy(exc) from exc
    except (CaptureFailed, ActivationFailed, MonitorError) as exc:
        logger.warning("calibration %d not activated: %s", calibration_id, exc)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc
    return CalibrationDetail.from_row(row)


@router.post(
    "/cycles",
    summary="Run a surveillance cycle of a view now and wait for it",
    responses={
        404: {"description": "no view has this name"},
        409: {"description": "the view is in a cycle right now"},
        **_NO_DAEMON,
    },
)
def run_cycle_route(
    key: AdminKey, session: SessionDep, monitor: MonitorDep, body: CycleRunRequest
) -> CycleDetail:
    """The finished cycle with its measurements; audited as "cycle.run"."""
    session.commit()  # hold no database lock while the cycle writes from its own thread
    with _daemon_answers(body.view):
        cycle_id = monitor.run_cycle_now(body.view)
    row = get_cycle(session, cycle_id)
    if row is None:
        logger.error("view %s: the daemon ran cycle %d but it is not stored", body.view, cycle_id)
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, f"cycle {cycle_id} not stored")
    record_audit(
        session,
        key.name,
        "cycle.run",
        f"cycle:{cycle_id}",
        {"view": body.view, "outcome": row.outcome},
    )
    return CycleDetail.from_row(row)


CONDUCTOR_BODY = Body(
    description='Optional staff marks, {"marks": {"A": [[u, v], ...]}}: left-image pixels '
    "clicked on the line at the view's presets. Without marks every configured phase is "
    "refitted from its configured catenary; with them, only the marked phases, from the marks.",
    examples=[{}, {"marks": {"A": [[812.0, 96.5], [820.2, 80.1], [650.0, 91.0]]}}],
)


@router.post(
    "/views/{view}/conductors/fit",
    summary="Measure each conductor's sag at the view's presets (nothing is changed)",
    responses={
        404: {"description": "no view has this name"},
        409: {"description": "the view is busy or has no usable active calibration"},
        422: {"description": "the marks are malformed or name an unknown phase"},
        **_NO_DAEMON,
    },
)
def fit_conductors_route(
    key: AdminKey,
    session: SessionDep,
    monitor: MonitorDep,
    view: Annotated[str, Path(pattern=VIEW_NAME_PATTERN, description="view name")],
    body: Annotated[dict[str, Any] | None, CONDUCTOR_BODY] = None,
) -> dict[str, Any]:
    """The domes go to the view's presets; a fresh pair, re-registered against the active
    calibration, gives each phase's sag with its 1-sigma next to the configured one, or the
    reason it could not be measured well enough (`sag_m` null, `error`). Staff then update
    `sag_m` in the tower's config. Audited as "conductors.fit"."""
    marks = None
    if body:
        try:
            marks = parse_marks(body)
        except InputError as exc:
            raise input_error(("body", "marks"), str(exc)) from exc
    session.commit()  # hold no database lock while the domes move and the fit runs
    with _daemon_answers(view):
        try:
            answer = monitor.measure_conductors(view, marks)
        except UnknownConductor as exc:
            raise input_error(("body", "marks"), str(exc)) from exc
        except NotCalibrated as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    measured = {c["name"]: c["sag_m"] for c in answer["conductors"]}
    record_audit(session, key.name, "conductors.fit", f"view:{view}", {"sag_m": measured})
    logger.info("view %s: conductors measured for %s: %s", view, key.name, measured)
    return answer
