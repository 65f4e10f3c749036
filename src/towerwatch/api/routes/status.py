"""The tower's status: cameras and view schedules from the daemon, cycles and calibrations
from the database."""

from __future__ import annotations

import logging

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api.deps import OptionalMonitorDep, ViewerKey
from towerwatch.api.readcache import ReadCache
from towerwatch.api.schemas import (
    ActiveCalibrationRef,
    CameraStatus,
    Cycle,
    DatabaseStatus,
    Status,
    StoreAndForwardStatus,
    ViewStatus,
)
from towerwatch.monitoring.service import MonitorError, MonitorStatus, ViewRuntime
from towerwatch.storage.calibrations import active_calibrations
from towerwatch.storage.cycles import last_cycle_per_view
from towerwatch.storage.forward import database_unavailable

logger = logging.getLogger(__name__)

router = APIRouter(tags=["status"])

_Rows = tuple[dict[str, Cycle], dict[str, ActiveCalibrationRef]]


def _database_part(factory: sessionmaker[Session]) -> _Rows:
    """Each view's last cycle and active calibration, read in one short transaction."""
    with factory.begin() as session:
        last = last_cycle_per_view(session)
        active = active_calibrations(session)
        return (
            {view: Cycle.from_row(row) for view, row in last.items()},
            {view: ActiveCalibrationRef.from_row(row) for view, row in active.items()},
        )


@router.get("/status", summary="Cameras, views, last cycles and active calibrations")
async def status_route(_key: ViewerKey, monitor: OptionalMonitorDep, request: Request) -> Status:
    """The daemon's live state (if one is attached) joined with what the database holds.

    Without a daemon the views are those the database knows (cycles or active calibrations),
    and their schedule fields are null. The daemon is asked on every request; the database
    part comes from the app's read cache (1 s, dropped by any write of this process).
    """
    tower_id: str = request.app.state.tower_id
    started_at = request.app.state.started_at
    cameras: list[CameraStatus] = []
    runtimes: dict[str, ViewRuntime] = {}
    live: MonitorStatus | None = None
    if monitor is not None:
        try:
            live = await run_in_threadpool(monitor.status)
        except MonitorError as exc:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc
        tower_id = live.tower_id or tower_id
        started_at = live.started_at
        cameras = [CameraStatus.from_health(camera) for camera in live.cameras]
        runtimes = {view.name: view for view in live.views}
    spool = live.extra.get("store_and_forward") if live is not None else None
    database = DatabaseStatus(ok=True)
    cache: ReadCache = request.app.state.read_cache
    factory: sessionmaker[Session] = request.app.state.session_factory
    try:
        last, active = await cache.fetch(
            ("status",), lambda: run_in_threadpool(_database_part, factory)
        )
    except Exception as exc:
        if not database_unavailable(exc):
            raise
        logger.warning("status: database unavailable: %s", str(exc).splitlines()[0][:200])
        last, active = {}, {}
        database = DatabaseStatus(ok=False, detail="database unavailable")
    names = list(runtimes) if monitor is not None else sorted(set(last) | set(active))
    views = [
        ViewStatus.from_parts(name, runtimes.get(name), last.get(name), active.get(name))
        for name in names
    ]
    return Status(
        tower_id=tower_id,
        started_at=started_at,
        monitor=monitor is not None,
        cameras=cameras,
        views=views,
        database=database,
        store_and_forward=StoreAndForwardStatus(**spool) if spool else None,
    )
