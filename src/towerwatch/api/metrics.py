"""Prometheus metrics of the tower, evaluated at scrape time (prometheus_client).

Each app builds its own `CollectorRegistry` (nothing global, nothing at import time) holding
a `TowerCollector`: a few grouped COUNT queries and one `MonitorService.status()` call per
scrape, so a scrape stays cheap however many alarms and cycles the database holds. With the
app's read cache the counts are reused for up to its TTL (1 s) until this process writes;
the daemon's gauges are read on every scrape.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, ProcessCollector
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api.readcache import ReadCache
from towerwatch.monitoring.service import MonitorError, MonitorService
from towerwatch.storage.cycles import CYCLE_OUTCOMES, last_cycle_per_view
from towerwatch.storage.models import ALARM_KINDS, SEVERITIES, Alarm, Cycle

logger = logging.getLogger(__name__)

_COUNTS_KEY = ("metrics", "counts")
# active alarms by (kind, severity); finished cycles by (view, outcome); newest cycle per view
_Counts = tuple[dict[tuple[str, str], int], dict[tuple[str, str], int], dict[str, float]]


class TowerCollector(Collector):
    """Alarm, cycle, camera and view gauges read from the database and the daemon."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        monitor: MonitorService | None,
        cache: ReadCache | None = None,
    ) -> None:
        self._session_factory = session_factory
        self._monitor = monitor
        self._cache = cache

    def _counts(self) -> _Counts:
        """Active alarms by kind and severity, finished cycles by view and outcome, and each
        view's newest cycle time: from the read cache, else three queries."""
        cached = self._cache.get(_COUNTS_KEY) if self._cache is not None else None
        if cached is not None:
            counts: _Counts = cached
            return counts
        generation = self._cache.generation if self._cache is not None else 0
        with self._session_factory() as session:
            alarm_counts = session.execute(
                select(Alarm.kind, Alarm.severity, func.count())
                .where(Alarm.active.is_(True))
                .group_by(Alarm.kind, Alarm.severity)
            ).all()
            cycle_counts = session.execute(
                select(Cycle.view, Cycle.outcome, func.count())
                .where(Cycle.outcome.is_not(None))
                .group_by(Cycle.view, Cycle.outcome)
            ).all()
            newest = last_cycle_per_view(session)  # by max(id): an index-only lookup
            counts = (
                {(str(kind), str(severity)): int(n) for kind, severity, n in alarm_counts},
                {(str(view), str(outcome)): int(n) for view, outcome, n in cycle_counts},
                {
                    view: (cycle.finished or cycle.started).timestamp()
                    for view, cycle in newest.items()
                },
            )
        if self._cache is not None:
            self._cache.put(_COUNTS_KEY, counts, generation)
        return counts

    def collect(self) -> Iterator[Metric]:
        """The metric families of one scrape."""
        views = self._monitor.view_names() if self._monitor is not None else []
        yield from self._database_families(views)
        if self._monitor is not None:
            yield from self._monitor_families()

    def _database_families(self, views: list[str]) -> Iterator[Metric]:
        up = GaugeMetricFamily("towerwatch_database_up", "1 if the database answered this scrape.")
        alarms = GaugeMetricFamily(
            "towerwatch_alarms_active", "Active alarms.", labels=["kind", "severity"]
        )
        # A gauge although named _total: retention deletes old cycles, so the count can fall.
        cycles = GaugeMetricFamily(
            "towerwatch_cycles_total",
            "Finished cycles kept in the database (retention removes old ones).",
            labels=["view", "outcome"],
        )
        last = GaugeMetricFamily(
            "towerwatch_last_cycle_timestamp_seconds",
            "Unix time the view's newest cycle finished (started, while it runs).",
            labels=["view"],
        )
        try:
            alarm_counts, cycle_counts, newest = self._counts()
        except SQLAlchemyError as exc:
            logger.warning("metrics: database query failed: %s", type(exc).__name__)
            up.add_metric([], 0.0)
            yield up
            return
        up.add_metric([], 1.0)
        yield up
        # Every combination is exported, zeros included, so series do not vanish.
        by_kind = {(kind, severity): 0 for kind in ALARM_KINDS for severity in SEVERITIES}
        by_kind.update(alarm_counts)
        for (kind, severity), n in sorted(by_kind.items()):
            alarms.add_metric([kind, severity], float(n))
        yield alarms
        by_outcome = {(view, outcome): 0 for view in views for outcome in CYCLE_OUTCOMES}
        by_outcome.update(cycle_counts)
        for (view, outcome), n in sorted(by_outcome.items()):
            cycles.add_metric([view, outcome], float(n))
        yield cycles
        for view, stamp in sorted(newest.items()):
            last.add_metric([view], stamp)
        yield last

    def _monitor_families(self) -> Iterator[Metric]:
        assert self._monitor is not None
        try:
            status = self._monitor.status()
        except MonitorError as exc:
            logger.warning("metrics: daemon status unavailable: %s", exc)
            return
        online = GaugeMetricFamily(
            "towerwatch_camera_online", "1 if the camera answers and streams.", labels=["camera"]
        )
        for camera in status.cameras:
            online.add_metric([camera.name], 1.0 if camera.online else 0.0)
        yield online
        running = GaugeMetricFamily(
            "towerwatch_view_running", "1 while a cycle or capture holds the view.", labels=["view"]
        )
        pending = GaugeMetricFamily(
            "towerwatch_flags_pending",
            "Flagged points waiting for the view's next cycle.",
            labels=["view"],
        )
        for view in status.views:
            running.add_metric([view.name], 1.0 if view.running else 0.0)
            pending.add_metric([view.name], float(view.pending_flags))
        yield running
        yield pending
        spool = status.extra.get("store_and_forward")
        if spool:
            queued = GaugeMetricFamily(
                "towerwatch_spool_reports", "Cycle reports queued on disk for the database."
            )
            queued.add_metric([], float(spool["queued"]))
            yield queued
            age = GaugeMetricFamily(
                "towerwatch_spool_oldest_age_seconds",
                "Age of the oldest queued cycle report (0 when none).",
            )
            age.add_metric([], float(spool["oldest_age_s"] or 0.0))
            yield age
            dropped = CounterMetricFamily(
                "towerwatch_spool_dropped_reports",
                "Non-alarm cycle reports dropped from a full spool.",
            )
            dropped.add_metric([], float(spool["dropped"]))
            yield dropped


def build_registry(
    session_factory: sessionmaker[Session],
    monitor: MonitorService | None,
    cache: ReadCache | None = None,
) -> CollectorRegistry:
    """A fresh registry with the tower's collector and this process's CPU/memory metrics."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(TowerCollector(session_factory, monitor, cache))
    ProcessCollector(registry=registry)
    return registry
