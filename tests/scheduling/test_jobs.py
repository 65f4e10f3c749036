"""The scheduler built from config, driven with a fake monitor and short intervals.

No timing asserts: runs are counted and ordered, with generous waits for them to happen.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from apscheduler.schedulers.background import BackgroundScheduler

from towerwatch.config.loader import load_config
from towerwatch.config.models import TowerConfig
from towerwatch.monitoring.service import CycleBusy
from towerwatch.scheduling.jobs import (
    HEALTH_JOB_ID,
    RETENTION_JOB_ID,
    build_scheduler,
    next_runs,
    view_job_id,
)

DEMO_TOML = Path(__file__).resolve().parents[2] / "configs" / "demo.toml"
WAIT_S = 20.0


class FakeMonitor:
    """Counts cycles per view and how many ran at once; each cycle takes `duration_s`."""

    def __init__(self, duration_s: float = 0.0) -> None:
        self.duration_s = duration_s
        self.cond = threading.Condition()
        self.running: Counter[str] = Counter()
        self.max_running: Counter[str] = Counter()
        self.calls: list[tuple[str, str]] = []
        self.health_checks = 0
        self.raise_first: type[BaseException] | None = None

    def run_view_cycle(self, view: str, trigger: str = "schedule") -> None:
        with self.cond:
            self.running[view] += 1
            self.max_running[view] = max(self.max_running[view], self.running[view])
            error, self.raise_first = self.raise_first, None
        try:
            time.sleep(self.duration_s)
            if error is not None:
                raise error(f"view {view}: injected")
        finally:
            with self.cond:
                self.running[view] -= 1
                self.calls.append((view, trigger))
                self.cond.notify_all()

    def health_check(self) -> None:
        with self.cond:
            self.health_checks += 1
            self.cond.notify_all()

    def count(self, view: str) -> int:
        with self.cond:
            return sum(1 for v, _ in self.calls if v == view)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
            return True


def _config(
    intervals_s: dict[str, float],
    *,
    jitter_s: float = 0.0,
    coalesce: bool = True,
    misfire_grace_s: float = 60.0,
    disabled: tuple[str, ...] = (),
) -> TowerConfig:
    """The demo config with the given views; intervals set after validation (below its 10 s)."""
    cfg = load_config(DEMO_TOML, env={})
    template = cfg.views[0]
    cfg.views = [
        template.model_copy(update={"name": name, "enabled": name not in disabled})
        for name in intervals_s
    ]
    for view in cfg.views:
        view.interval_s = intervals_s[view.name]
    cfg.schedule = cfg.schedule.model_copy(
        update={"jitter_s": jitter_s, "coalesce": coalesce, "misfire_grace_s": misfire_grace_s}
    )
    return cfg


@pytest.fixture
def schedulers() -> Iterator[list[BackgroundScheduler]]:
    made: list[BackgroundScheduler] = []
    yield made
    for s in made:
        if s.running:
            s.shutdown(wait=True)


def test_jobs_registered_per_enabled_view_with_utc(
    schedulers: list[BackgroundScheduler],
) -> None:
    cfg = _config({"a": 30.0, "b": 60.0, "off": 30.0}, disabled=("off",))
    s = build_scheduler(cfg, FakeMonitor(), retention_job=lambda: None)
    schedulers.append(s)
    ids = {job.id for job in s.get_jobs()}
    assert ids == {view_job_id("a"), view_job_id("b"), HEALTH_JOB_ID, RETENTION_JOB_ID}
    job = s.get_job(view_job_id("a"))
    assert job.max_instances == 1 and job.coalesce is True and job.misfire_grace_time == 60
    assert str(s.timezone) == "UTC"
    assert next_runs(s) == {"a": None, "b": None}  # not started yet
    before = datetime.now(UTC)
    s.start(paused=True)
    runs = next_runs(s)
    assert set(runs) == {"a", "b"}
    for name, interval_s in (("a", 30.0), ("b", 60.0)):
        when = runs[name]
        assert when is not None and when.tzinfo is not None
        assert before + timedelta(seconds=interval_s - 1) <= when
        assert when <= datetime.now(UTC) + timedelta(seconds=interval_s)
    s.pause_job(view_job_id("a"))
    assert next_runs(s)["a"] is None


def test_no_retention_job_without_one(schedulers: list[BackgroundScheduler]) -> None:
    s = build_scheduler(_config({"a": 30.0}), FakeMonitor())
    schedulers.append(s)
    assert {job.id for job in s.get_jobs()} == {view_job_id("a"), HEALTH_JOB_ID}


def test_a_view_never_overlaps_itself(schedulers: list[BackgroundScheduler]) -> None:
    monitor = FakeMonitor(duration_s=0.3)  # three times the interval
    s = build_scheduler(_config({"a": 0.1, "b": 0.1}), monitor)
    schedulers.append(s)
    s.start()
    assert monitor.wait_for(lambda: monitor.count("a") >= 4 and monitor.count("b") >= 4)
    s.shutdown(wait=True)
    assert monitor.max_running["a"] == 1
    assert monitor.max_running["b"] == 1
    assert {trigger for _, trigger in monitor.calls} == {"schedule"}


def test_health_check_runs_at_start(schedulers: list[BackgroundScheduler]) -> None:
    monitor = FakeMonitor()
    s = build_scheduler(_config({"a": 3600.0}), monitor)
    schedulers.append(s)
    s.start()
    assert monitor.wait_for(lambda: monitor.health_checks >= 1)
    assert monitor.count("a") == 0


@pytest.mark.parametrize(("coalesce", "expected_runs"), [(True, 1), (False, 4)])
def test_missed_runs_coalesce(
    schedulers: list[BackgroundScheduler], coalesce: bool, expected_runs: int
) -> None:
    """Four ticks missed while paused: one run when coalescing, four otherwise."""
    monitor = FakeMonitor()
    cfg = _config({"a": 30.0}, coalesce=coalesce, misfire_grace_s=1000.0)
    s = build_scheduler(cfg, monitor)
    schedulers.append(s)
    s.start(paused=True)
    # Ticks due at -100, -70, -40 and -10 s, all within the misfire grace.
    s.modify_job(view_job_id("a"), next_run_time=datetime.now(UTC) - timedelta(seconds=100))
    s.resume()
    assert monitor.wait_for(lambda: monitor.count("a") >= expected_runs)
    s.shutdown(wait=True)  # a job's missed run times all run in one instance: count is final
    assert monitor.count("a") == expected_runs


def test_jitter_stays_within_bounds(schedulers: list[BackgroundScheduler]) -> None:
    s = build_scheduler(_config({"a": 60.0}, jitter_s=5.0), FakeMonitor())
    schedulers.append(s)
    trigger = s.get_job(view_job_id("a")).trigger
    start = trigger.start_date  # each tick: the previous one + interval + jitter
    delays_s = [
        (trigger.get_next_fire_time(start, start) - start).total_seconds() for _ in range(300)
    ]
    assert all(60.0 <= d <= 65.0 for d in delays_s), (min(delays_s), max(delays_s))
    assert max(delays_s) - min(delays_s) > 2.5  # really random, not a fixed offset


def test_no_jitter_means_exact_interval(schedulers: list[BackgroundScheduler]) -> None:
    s = build_scheduler(_config({"a": 60.0}, jitter_s=0.0), FakeMonitor())
    schedulers.append(s)
    trigger = s.get_job(view_job_id("a")).trigger
    start = trigger.start_date
    assert {trigger.get_next_fire_time(start, start) - start for _ in range(20)} == {
        timedelta(seconds=60)
    }


@pytest.mark.parametrize("error", [CycleBusy, RuntimeError])
def test_a_failing_cycle_does_not_stop_the_schedule(
    schedulers: list[BackgroundScheduler], error: type[BaseException]
) -> None:
    monitor = FakeMonitor()
    monitor.raise_first = error
    s = build_scheduler(_config({"a": 0.1}), monitor)
    schedulers.append(s)
    s.start()
    assert monitor.wait_for(lambda: monitor.count("a") >= 3)
    assert s.running
