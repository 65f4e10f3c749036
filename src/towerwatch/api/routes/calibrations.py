"""Calibrations: list (summaries with residuals) and detail (with the calibration document)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from sqlalchemy.orm import Session

from towerwatch.api.deps import SessionDep, ViewerKey
from towerwatch.api.readcache import cached_json
from towerwatch.api.schemas import (
    MAX_ROW_ID,
    VIEW_NAME_PATTERN,
    Calibration,
    CalibrationDetail,
    CalibrationList,
)
from towerwatch.storage.calibrations import get_calibration, list_calibrations

router = APIRouter(prefix="/calibrations", tags=["calibrations"])

CalibrationId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="calibration id")]
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "no calibration has this id"}}


@router.get("", summary="List calibrations, newest first", response_model=CalibrationList)
async def list_calibrations_route(
    _key: ViewerKey,
    request: Request,
    view: Annotated[str | None, Query(pattern=VIEW_NAME_PATTERN)] = None,
) -> Response:
    """Every stored calibration (optionally of one view), without the documents."""

    def read(session: Session) -> CalibrationList:
        rows = list_calibrations(session, view=view)
        return CalibrationList(items=[Calibration.from_row(row) for row in rows])

    state = request.app.state
    body = await cached_json(state.read_cache, state.session_factory, ("calibrations", view), read)
    return Response(body, media_type="application/json")


@router.get("/{calibration_id}", summary="One calibration with its document", responses=_NOT_FOUND)
def get_calibration_route(
    _key: ViewerKey, session: SessionDep, calibration_id: CalibrationId
) -> CalibrationDetail:
    """The calibration, its per-marker residuals, PTZ poses, reference paths and document."""
    row = get_calibration(session, calibration_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no calibration {calibration_id}")
    return CalibrationDetail.from_row(row)
