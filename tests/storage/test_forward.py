"""Store and forward: the bounded spool, report round trips, idempotent apply, and the writer
against a database that goes away (a locked SQLite file; PostgreSQL behind a proxy that is
cut) and comes back: every report is written once, in order, alarms never dropped."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from dataclasses import replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from net_support import TcpProxy
from pg_support import empty_database
from towerwatch.storage import migrate
from towerwatch.storage.alarms import ClearanceObservation
from towerwatch.storage.cycles import CycleRecord, MeasurementRecord, start_cycle
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.forward import (
    CycleReport,
    DeviceAlarmRecord,
    ObservedAlarm,
    StoreAndForward,
    apply_report,
    report_from_dict,
    report_to_dict,
)
from towerwatch.storage.models import Alarm, Cycle, Measurement
from towerwatch.storage.spool import Spool

T0 = datetime(2026, 12, 13, 10, 0, tzinfo=UTC)
VIEW = "span12"


def _report(k: int, *, alarm: bool, cycle_id: int | None = None) -> CycleReport:
    at = T0 + timedelta(minutes=k)
    record = CycleRecord(
        finished=at,
        outcome="alarm" if alarm else "clear",
        fault=None,
        capture_left_at=at,
        capture_right_at=at + timedelta(milliseconds=5),
        skew_s=0.005,
        ptz_poses={"left": {"pan_deg": 1.0, "tilt_deg": -2.0, "zoom": 3.0}},
        registration_residual_px=0.1,
        stage_timings_s={"capture": 0.1},
        detections=1 if alarm else 0,
        preprocess={
            side: {
                "frames": 3,
                "used": [0, 2],
                "refused": [{"index": 1, "reason": "low correlation"}],
                "moved": [],
                "note": None,
            }
            for side in ("left", "right")
        },
    )
    base = CycleReport(VIEW, at, "schedule", None, cycle_id, record, at, clear_evaluated=True)
    if not alarm:
        return base
    m = MeasurementRecord(
        measured_at=at,
        X_gcs=(-24.0, 250.0, 21.0 + 0.01 * k),
        sigma_gcs_m=(0.1, 0.3, 0.1),
        height_m=21.0,
        clearance_m=3.7,
        clearance_sigma_m=0.07,
        clearance_vertical_m=3.7,
        clearance_vertical_sigma_m=0.07,
        clearance_horizontal_m=None,
        clearance_horizontal_sigma_m=None,
        conductor="A",
        object_class="crane",
        source="baseline",
    )
    obs = ClearanceObservation(
        VIEW, f"{VIEW}:clearance:-12:125", "critical", 3.7, 21.0, m.X_gcs, at, "A"
    )
    return replace(
        base,
        measurements=(m,),
        alarms=(ObservedAlarm(obs, 0),),
        fingerprints_seen=(obs.fingerprint,),
        device_alarms=(DeviceAlarmRecord("camera_moved", "warning", "left drifted"),),
    )


# -- the spool ------------------------------------------------------------------------------


def test_spool_keeps_order_and_drops_the_oldest_non_alarm_first(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", max_records=4)
    for k, keep in enumerate([False, True, False, True]):
        assert spool.append({"k": k}, keep=keep)
    assert spool.append({"k": 4}, keep=False)  # full: the oldest unkept (k=0) goes
    assert [i.body["k"] for i in spool.items()] == [1, 2, 3, 4]
    assert spool.append({"k": 5}, keep=True)  # k=2 goes
    assert spool.append({"k": 6}, keep=True)  # k=4 goes
    assert [i.body["k"] for i in spool.items()] == [1, 3, 5, 6]
    assert not spool.append({"k": 7}, keep=False)  # only alarms left: the new one is dropped
    assert spool.append({"k": 8}, keep=True)  # an alarm is kept even over the bound
    assert [i.body["k"] for i in spool.items()] == [1, 3, 5, 6, 8]
    stats = spool.stats()
    assert stats.records == 5 and stats.dropped_total == 4 and stats.oldest_age_s is not None
    # A new process continues the sequence after what is on disk.
    again = Spool(tmp_path / "spool", max_records=100)
    again.append({"k": 9}, keep=False)
    assert [i.body["k"] for i in again.items()] == [1, 3, 5, 6, 8, 9]


def test_spool_bounds_bytes_and_moves_unreadable_files_aside(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", max_records=100, max_bytes=60)
    for k in range(5):
        spool.append({"k": k, "pad": "x" * 10}, keep=False)
    assert spool.stats().bytes <= 60
    assert [i.body["k"] for i in spool.items()][-1] == 4
    bad = sorted((tmp_path / "spool").glob("*.json"))[0]
    bad.write_text("{not json")
    names = [i.body["k"] for i in spool.items()]
    assert len(names) == spool.stats().records
    assert (tmp_path / "spool" / "rejected" / bad.name).exists()
    assert spool.stats().rejected_total == 1
    with pytest.raises(ValueError, match="positive"):
        Spool(tmp_path / "x", max_records=0)


# -- reports --------------------------------------------------------------------------------


def test_report_round_trips_through_json() -> None:
    report = _report(3, alarm=True, cycle_id=7)
    text = json.dumps(report_to_dict(report))
    back = report_from_dict(json.loads(text))
    assert back == report
    # A report queued before the preprocess field existed still reads (as off).
    older = report_to_dict(report)
    del older["record"]["preprocess"]
    assert report_from_dict(older).record.preprocess is None
    assert back.carries_alarms and not _report(1, alarm=False).carries_alarms
    with pytest.raises(ValueError, match="cycle-report"):
        report_from_dict({"format": "other"})


@pytest.fixture
def sqlite_factory(tmp_path: Path) -> Iterator[tuple[sessionmaker[Session], Path]]:
    path = tmp_path / "tw.db"
    migrate.upgrade(f"sqlite:///{path}")
    # 0.2 s busy timeout: a locked file counts as "away" quickly
    engine = make_engine(f"sqlite:///{path}", connect_args={"timeout": 0.2})
    yield make_session_factory(engine), path
    engine.dispose()


def _count(factory: sessionmaker[Session], model: type) -> int:
    with factory() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def test_applying_a_report_twice_writes_it_once(
    sqlite_factory: tuple[sessionmaker[Session], Path],
) -> None:
    factory, _ = sqlite_factory
    report = _report(1, alarm=True)
    with factory() as s:
        first = apply_report(s, report)
        s.commit()
    with factory() as s:
        again = apply_report(s, report)
        s.commit()
    assert again.already and again.cycle_id == first.cycle_id
    assert _count(factory, Cycle) == 1 and _count(factory, Measurement) == 1
    with factory() as s:
        alarm = s.scalars(select(Alarm).where(Alarm.kind == "clearance")).one()
        assert alarm.count == 1
        measurement = s.scalars(select(Measurement)).one()
        assert measurement.alarm_id == alarm.id  # the report's index became the row's id


def test_a_report_finishes_the_row_a_restart_marked_interrupted(
    sqlite_factory: tuple[sessionmaker[Session], Path],
) -> None:
    factory, _ = sqlite_factory
    with factory() as s:
        row = start_cycle(s, VIEW, None, T0, "schedule")
        row.state = "interrupted"  # what mark_interrupted did while the report waited
        s.commit()
        cycle_id = row.id
    with factory() as s:
        applied = apply_report(s, _report(2, alarm=False, cycle_id=cycle_id))
        s.commit()
    assert applied.cycle_id == cycle_id and not applied.already
    with factory() as s:
        cycle = s.get(Cycle, cycle_id)
        assert cycle is not None and cycle.state == "done" and cycle.outcome == "clear"


# -- the writer, with the database away -----------------------------------------------------


def test_a_locked_sqlite_file_queues_reports_and_the_drain_writes_them_in_order(
    sqlite_factory: tuple[sessionmaker[Session], Path], tmp_path: Path
) -> None:
    factory, path = sqlite_factory
    store = StoreAndForward(factory, Spool(tmp_path / "spool"))
    assert store.write(_report(0, alarm=True)).applied is not None  # the database answers
    lock = sqlite3.connect(path, timeout=0.1)
    lock.execute("BEGIN EXCLUSIVE")  # another process holds the file
    try:
        reports = [_report(k, alarm=k % 2 == 1) for k in range(1, 6)]
        written = [store.write(r) for r in reports]
        assert all(w.queued and w.applied is None for w in written)
        assert store.stats().records == 5  # type: ignore[union-attr]
        assert store.drain().remaining == 5  # still locked: nothing lost, nothing applied
    finally:
        lock.rollback()
        lock.close()
    # Back: the next write first drains the queue, in order, then writes itself.
    last = store.write(_report(6, alarm=False))
    assert last.applied is not None and not last.queued
    assert store.stats().records == 0  # type: ignore[union-attr]
    with factory() as s:
        rows = s.scalars(select(Cycle).order_by(Cycle.id)).all()
        assert [r.started for r in rows] == [T0 + timedelta(minutes=k) for k in range(7)]
        assert {r.state for r in rows} == {"done"}
        # The queued reports' pre-processing record made it through the spool to the rows.
        assert all(r.preprocess == reports[0].record.preprocess for r in rows)
        assert rows[1].preprocess is not None and rows[1].preprocess["left"]["used"] == [0, 2]
        alarm = s.scalars(select(Alarm).where(Alarm.kind == "clearance")).one()
        assert alarm.count == 4  # reports 0, 1, 3 and 5 saw it: one alarm, deduplicated
        assert alarm.active  # one clear report at a time never reaches N = 3


@pytest.mark.postgres
def test_postgresql_going_away_and_back(tmp_path: Path) -> None:
    with empty_database("postgresql", tmp_path) as url:
        migrate.upgrade(url)
        parsed = make_url(url)
        proxy = TcpProxy(parsed.host or "127.0.0.1", parsed.port or 5432)
        engine = make_engine(
            parsed.set(host="127.0.0.1", port=proxy.port), connect_args={"connect_timeout": 2}
        )
        try:
            factory = make_session_factory(engine)
            store = StoreAndForward(factory, Spool(tmp_path / "spool"))
            assert store.write(_report(0, alarm=False)).applied is not None
            proxy.cut()  # the server went away, pooled connections die with it
            queued = [store.write(_report(k, alarm=True)) for k in (1, 2)]
            assert all(w.queued for w in queued)
            drained = store.drain()
            assert drained.remaining == 2 and drained.stopped_by
            proxy.restore()
            assert store.drain().remaining == 0
            assert _count(factory, Cycle) == 3
            with factory() as s:
                alarm = s.scalars(select(Alarm).where(Alarm.kind == "clearance")).one()
                assert alarm.count == 2
        finally:
            engine.dispose()
            proxy.close()


def test_an_unappliable_report_is_moved_aside_not_retried_forever(
    sqlite_factory: tuple[sessionmaker[Session], Path], tmp_path: Path
) -> None:
    factory, _ = sqlite_factory
    spool = Spool(tmp_path / "spool")
    spool.append({"format": "towerwatch.cycle-report/1", "view": VIEW}, keep=False)  # no fields
    bad = report_to_dict(_report(1, alarm=False))
    bad["trigger"] = "bogus"  # start_cycle refuses it: a bug, not an outage
    spool.append(bad, keep=False)
    spool.append(report_to_dict(_report(2, alarm=False)), keep=False)
    result = StoreAndForward(factory, spool).drain()
    assert (result.applied, result.rejected, result.remaining) == (1, 2, 0)
    assert len(list((tmp_path / "spool" / "rejected").iterdir())) == 2
