"""The flag endpoint: operators and external detectors post points for a view's next cycle."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status

from towerwatch.api.deps import MonitorDep, OperatorKey
from towerwatch.api.schemas import MAX_SOURCE_CHARS, VIEW_NAME_PATTERN, FlagAccepted, FlagRequest
from towerwatch.monitoring.detector import Candidate, FlagQueueFull
from towerwatch.monitoring.service import MonitorError, MonitorService, UnknownView

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/views", tags=["flags"])

ViewPath = Annotated[str, Path(pattern=VIEW_NAME_PATTERN, description="view name")]
_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"description": "no view has this name"},
    429: {"description": "the view's queue of flagged points is full"},
    503: {"description": "no surveillance daemon attached"},
}


@router.post(
    "/{view}/flags",
    status_code=status.HTTP_202_ACCEPTED,
    summary="Flag a point or box for the view's next cycle",
    responses=_RESPONSES,
)
def flag_route(
    key: OperatorKey, monitor: MonitorDep, view: ViewPath, body: FlagRequest
) -> FlagAccepted:
    """Queue a candidate in the left image (pixels); the next cycle matches and measures it."""
    candidate = Candidate(
        uv_left=body.left,
        box_left=body.box,
        uv_right=body.right,
        object_class=body.object_class,
        source=body.source or f"operator:{key.name}"[:MAX_SOURCE_CHARS],
        score=body.score,
    )
    try:
        monitor.flag(view, candidate)
    except UnknownView as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no view {view}") from exc
    except FlagQueueFull as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc)) from exc
    except MonitorError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc
    logger.info("view %s: %s flagged by key %s", view, candidate.source, key.name)
    return FlagAccepted(view=view, pending=pending_flags(monitor, view))


def pending_flags(monitor: MonitorService, view: str) -> int | None:
    """How many flags wait for the view's next cycle, as the daemon reports it."""
    try:
        views = monitor.status().views
    except MonitorError:
        return None
    return next((v.pending_flags for v in views if v.name == view), None)
