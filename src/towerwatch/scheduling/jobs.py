"""The daemon's APScheduler: one job per enabled view, a camera health job, a retention job.

View jobs never overlap (`max_instances=1`: a tick that comes while the previous cycle still
runs is skipped, not queued), missed ticks are coalesced into one run when
`schedule.coalesce` is set, a late tick still runs within `schedule.misfire_grace_s`, and each
tick is delayed by a random 0..`schedule.jitter_s` seconds so that towers do not all hit a
shared uplink at once. The scheduler works in UTC. A job that raises is logged by APScheduler
and runs again at its next tick; the scheduler thread itself never dies of a cycle.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Protocol

from apscheduler.executors.pool import ThreadPoolExecutor
from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.interval import IntervalTrigger

from towerwatch.config.models import TowerConfig
from towerwatch.monitoring.service import CycleBusy, MonitorError
from towerwatch.storage.retention import RetentionReport, sweep

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

logger = logging.getLogger(__name__)

VIEW_JOB_PREFIX = "view:"
HEALTH_JOB_ID = "health"
RETENTION_JOB_ID = "retention"
DRAIN_JOB_ID = "spool-drain"


class ScheduledMonitor(Protocol):
    """What the scheduler calls on the monitor (monitoring.runtime.Monitor)."""

    def run_view_cycle(self, view: str, trigger: str = "schedule") -> object:
        """Run one cycle of the view (CycleBusy when it is in one already)."""
        ...

    def health_check(self) -> object:
        """Probe every camera; open or resolve camera_offline alarms."""
        ...


def view_job_id(view: str) -> str:
    """The job id of a view's cycles.

    >>> view_job_id("span-ahead")
    'view:span-ahead'
    """
    return f"{VIEW_JOB_PREFIX}{view}"


def _run_view(monitor: ScheduledMonitor, view: str) -> None:
    """One scheduled tick of a view: a busy view (API cycle, reference capture) is skipped."""
    try:
        monitor.run_view_cycle(view, "schedule")
    except CycleBusy as exc:
        logger.info("view %s: scheduled cycle skipped: %s", view, exc)
    except MonitorError as exc:
        logger.warning("view %s: scheduled cycle not run: %s", view, exc)


def _run_health(monitor: ScheduledMonitor) -> None:
    """One camera health check."""
    monitor.health_check()


def build_scheduler(
    config: TowerConfig,
    monitor: ScheduledMonitor,
    retention_job: Callable[[], object] | None = None,
    drain_job: Callable[[], object] | None = None,
) -> BackgroundScheduler:
    """A not yet started BackgroundScheduler (UTC) with the view, health, retention and
    store-and-forward drain jobs."""
    schedule = config.schedule
    views = [v for v in config.views if v.enabled]
    scheduler = BackgroundScheduler(
        timezone=UTC,
        # One worker per view plus the housekeeping jobs: a long cycle never delays the health
        # check; the monitor serialises the views on the shared cameras.
        executors={"default": ThreadPoolExecutor(max_workers=len(views) + 2)},
        job_defaults={"max_instances": 1, "coalesce": schedule.coalesce},
    )
    misfire_grace_s = max(1, math.ceil(schedule.misfire_grace_s))
    for view in views:
        scheduler.add_job(
            _run_view,
            IntervalTrigger(
                seconds=view.interval_s, jitter=schedule.jitter_s or None, timezone=UTC
            ),
            args=(monitor, view.name),
            id=view_job_id(view.name),
            name=f"cycle of view {view.name}",
            max_instances=1,
            coalesce=schedule.coalesce,
            misfire_grace_time=misfire_grace_s,
        )
    now = datetime.now(UTC)
    scheduler.add_job(
        _run_health,
        IntervalTrigger(seconds=schedule.health_interval_s, timezone=UTC),
        args=(monitor,),
        id=HEALTH_JOB_ID,
        name="camera health check",
        next_run_time=now,  # learn at once whether the cameras answer
        max_instances=1,
        coalesce=True,
        misfire_grace_time=max(1, math.ceil(schedule.health_interval_s)),
    )
    if retention_job is not None:
        scheduler.add_job(
            retention_job,
            IntervalTrigger(seconds=schedule.retention_interval_s, timezone=UTC),
            id=RETENTION_JOB_ID,
            name="retention sweep",
            next_run_time=now,  # a daemon restarted daily must still sweep
            max_instances=1,
            coalesce=True,
            misfire_grace_time=max(1, math.ceil(schedule.retention_interval_s)),
        )
    if drain_job is not None:
        interval_s = config.storage.spool_drain_interval_s
        scheduler.add_job(
            drain_job,
            IntervalTrigger(seconds=interval_s, timezone=UTC),
            id=DRAIN_JOB_ID,
            name="store-and-forward drain",
            max_instances=1,
            coalesce=True,
            misfire_grace_time=max(1, math.ceil(interval_s)),
        )
    logger.info(
        "scheduler: %d view jobs (%s), health every %g s",
        len(views),
        ", ".join(f"{v.name} every {v.interval_s:g} s" for v in views) or "none",
        schedule.health_interval_s,
    )
    return scheduler


def next_runs(scheduler: BackgroundScheduler) -> dict[str, datetime | None]:
    """Next run (aware UTC) of each scheduled view; None while paused or not yet started."""
    out: dict[str, datetime | None] = {}
    for job in scheduler.get_jobs():
        if job.id.startswith(VIEW_JOB_PREFIX):
            when = getattr(job, "next_run_time", None)  # unset on a not yet started scheduler
            out[job.id[len(VIEW_JOB_PREFIX) :]] = None if when is None else when.astimezone(UTC)
    return out


def retention_job(
    config: TowerConfig, session_factory: sessionmaker[Session]
) -> Callable[[], RetentionReport]:
    """The retention sweep as a job: cycles and snapshots older than the storage limits go."""
    storage = config.storage

    def sweep_once() -> RetentionReport:
        now = datetime.now(UTC)
        with session_factory.begin() as session:
            report = sweep(
                session,
                config.data_dir,
                now,
                storage.retention_days,
                storage.snapshot_retention_days,
            )
        logger.info("retention sweep: %s", report)
        return report

    return sweep_once
