"""Alarm routes: list with filters and keyset pagination, detail, snapshot, acknowledge."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import AwareDatetime, TypeAdapter
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api.deps import CursorKeyDep, DataDirDep, OperatorKey, SessionDep, ViewerKey
from towerwatch.api.files import JPEG_RESPONSE, jpeg_response, read_confined
from towerwatch.api.readcache import cached_json
from towerwatch.api.schemas import (
    AckRequest,
    Alarm,
    AlarmDetail,
    AlarmKind,
    AlarmList,
    AlarmState,
    Severity,
)
from towerwatch.storage.alarms import (
    MAX_PAGE,
    AlarmFilters,
    AlarmNotFound,
    acknowledge,
    decode_cursor,
    get_alarm,
    list_alarms,
)
from towerwatch.storage.models import Alarm as AlarmRow

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/alarms", tags=["alarms"])

# The id column is a 32-bit integer on PostgreSQL: larger ids cannot exist, and must not reach
# the driver (which would fail with a 5xx).
AlarmId = Annotated[int, Path(ge=1, le=2**31 - 1, description="alarm id")]
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "no alarm has this id"}}


def _query_error(field: str, message: str, value: object) -> RequestValidationError:
    return RequestValidationError(
        [{"type": "value_error", "loc": ("query", field), "msg": message, "input": value}]
    )


_ALARM_LIST = TypeAdapter(AlarmList)


@router.get("", summary="List alarms, newest first", response_model=AlarmList)
async def list_alarms_route(
    request: Request,
    cursor_key: CursorKeyDep,
    _key: ViewerKey,
    kind: AlarmKind | None = None,
    state: Annotated[AlarmState | None, Query(description="active or resolved")] = None,
    acknowledged: bool | None = None,
    severity: Severity | None = None,
    view: Annotated[str | None, Query(min_length=1, max_length=64)] = None,
    since: Annotated[AwareDatetime | None, Query(description="last seen at or after")] = None,
    until: Annotated[AwareDatetime | None, Query(description="first seen at or before")] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 50,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
) -> Response:
    """Alarms matching every given filter, newest (last seen) first, one page at a time."""
    if since is not None and until is not None and since > until:
        raise _query_error("since", "since must not be after until", since.isoformat())
    if cursor is not None:
        try:
            decode_cursor(cursor, cursor_key)
        except ValueError as exc:
            raise _query_error("cursor", f"invalid cursor: {exc}", cursor) from exc
    filters = AlarmFilters(
        kind=kind,
        active=None if state is None else state == "active",
        acknowledged=acknowledged,
        severity=severity,
        view=view,
        since=since,
        until=until,
    )
    cache = request.app.state.read_cache
    factory = request.app.state.session_factory
    body = await cache.fetch(
        ("alarms", filters, limit, cursor),
        lambda: run_in_threadpool(_alarm_page_json, factory, filters, limit, cursor, cursor_key),
    )
    return Response(body, media_type="application/json")


def _alarm_page_json(
    factory: sessionmaker[Session],
    filters: AlarmFilters,
    limit: int,
    cursor: str | None,
    cursor_key: bytes,
) -> bytes:
    """One page as JSON bytes, read and encoded in one worker thread."""
    with factory.begin() as session:
        page = list_alarms(session, filters, limit, cursor, cursor_key)
        return _ALARM_LIST.dump_json(
            AlarmList(
                items=[Alarm.from_row(row) for row in page.items], next_cursor=page.next_cursor
            )
        )


@router.get(
    "/{alarm_id}",
    summary="One alarm with its measurement history",
    responses=_NOT_FOUND,
    response_model=AlarmDetail,
)
async def get_alarm_route(_key: ViewerKey, request: Request, alarm_id: AlarmId) -> Response:
    """The alarm and its measurements, oldest first; 404 if unknown."""

    def read(session: Session) -> AlarmDetail | None:
        row = get_alarm(session, alarm_id)
        return None if row is None else AlarmDetail.from_row(row)

    state = request.app.state
    body = await cached_json(state.read_cache, state.session_factory, ("alarm", alarm_id), read)
    if body is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no alarm {alarm_id}")
    return Response(body, media_type="application/json")


@router.get(
    "/{alarm_id}/snapshot",
    summary="The alarm's annotated snapshot",
    response_class=Response,
    responses={**JPEG_RESPONSE, 404: {"description": "no such alarm, or it has no snapshot"}},
)
def alarm_snapshot_route(
    session: SessionDep, _key: ViewerKey, data_dir: DataDirDep, alarm_id: AlarmId
) -> Response:
    """The left image of the worst sighting with the top point, the nearest conductor point
    and the clearance drawn (JPEG); 404 when there is none or its file is gone."""
    row = session.get(AlarmRow, alarm_id)
    image = None if row is None else read_confined(data_dir, row.snapshot_path, "snapshot")
    if image is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no snapshot of alarm {alarm_id}")
    return jpeg_response(image)


@router.post("/{alarm_id}/ack", summary="Acknowledge an alarm", responses=_NOT_FOUND)
def ack_alarm_route(
    session: SessionDep, key: OperatorKey, alarm_id: AlarmId, body: AckRequest
) -> Alarm:
    """Acknowledge (operator or admin), recording the key's name, the time and the comment.

    A second acknowledgement keeps the first one's record.
    """
    try:
        row = acknowledge(session, alarm_id, who=key.name, comment=body.comment)
    except AlarmNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no alarm {alarm_id}") from exc
    logger.info("alarm %s acknowledged by %s", alarm_id, key.name)
    return Alarm.from_row(row)
