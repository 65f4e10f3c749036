"""Cycle history: list (newest first, keyset by id), detail with measurements, snapshot."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from sqlalchemy.orm import Session

from towerwatch.api.deps import DataDirDep, SessionDep, ViewerKey
from towerwatch.api.files import JPEG_RESPONSE, jpeg_response, read_confined
from towerwatch.api.readcache import cached_json
from towerwatch.api.schemas import (
    MAX_ROW_ID,
    VIEW_NAME_PATTERN,
    Cycle,
    CycleDetail,
    CycleList,
)
from towerwatch.storage.cycles import get_cycle, list_cycles

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/cycles", tags=["cycles"])

MAX_CYCLE_PAGE = 200  # one more than this is asked of storage (its bound is higher)
CycleId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="cycle id")]
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "no cycle has this id"}}


@router.get("", summary="List cycles, newest first", response_model=CycleList)
async def list_cycles_route(
    _key: ViewerKey,
    request: Request,
    view: Annotated[str | None, Query(pattern=VIEW_NAME_PATTERN)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_CYCLE_PAGE)] = 50,
    before: Annotated[
        int | None, Query(ge=1, le=MAX_ROW_ID, description="only cycles with a smaller id")
    ] = None,
) -> Response:
    """One page of cycles (optionally of one view); pass next_before as before for the next."""

    def read(session: Session) -> CycleList:
        rows = list_cycles(session, view=view, limit=limit + 1, before_id=before)
        page = rows[:limit]
        next_before = page[-1].id if len(rows) > limit else None
        return CycleList(items=[Cycle.from_row(row) for row in page], next_before=next_before)

    state = request.app.state
    body = await cached_json(
        state.read_cache, state.session_factory, ("cycles", view, limit, before), read
    )
    return Response(body, media_type="application/json")


@router.get("/{cycle_id}", summary="One cycle with its measurements", responses=_NOT_FOUND)
def get_cycle_route(_key: ViewerKey, session: SessionDep, cycle_id: CycleId) -> CycleDetail:
    """The cycle and the points it measured, oldest first; 404 if unknown."""
    row = get_cycle(session, cycle_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no cycle {cycle_id}")
    return CycleDetail.from_row(row)


@router.get(
    "/{cycle_id}/snapshot",
    summary="The cycle's annotated snapshot",
    response_class=Response,
    responses={**JPEG_RESPONSE, 404: {"description": "no such cycle, or it has no snapshot"}},
)
def cycle_snapshot_route(
    _key: ViewerKey, session: SessionDep, data_dir: DataDirDep, cycle_id: CycleId
) -> Response:
    """The JPEG the cycle stored; 404 when there is none (or its file is gone)."""
    row = get_cycle(session, cycle_id)
    image = None if row is None else read_confined(data_dir, row.snapshot_path, "snapshot")
    if image is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no snapshot of cycle {cycle_id}")
    return jpeg_response(image)
