"""Storage on SQLite and PostgreSQL: migrations, pragmas, alarm services, keyset pagination.

PostgreSQL tests use a fresh schema on 127.0.0.1:5432 (override with TOWERWATCH_TEST_PG_URL).
They skip with a reason when the server is unreachable, and fail instead when
TOWERWATCH_REQUIRE_POSTGRES=1 (CI).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pg_support import empty_database
from towerwatch.storage import migrate
from towerwatch.storage.alarms import (
    AlarmFilters,
    AlarmNotFound,
    ClearanceObservation,
    acknowledge,
    clearance_fingerprint,
    get_alarm,
    list_alarms,
    record_clear_cycle,
    upsert_clearance_alarm,
    upsert_device_alarm,
)
from towerwatch.storage.engine import make_engine
from towerwatch.storage.models import Alarm, Audit, Base, Calibration, Cycle, Measurement

KEY = b"test-cursor-key"
T0 = datetime(2025, 6, 1, 12, 0, tzinfo=UTC)
TABLES = {"alarms", "api_keys", "audit", "calibrations", "cycles", "measurements"}


def _obs(
    fingerprint: str = "v1:clearance:1:2",
    clearance_m: float = 5.0,
    seen_at: datetime = T0,
    severity: str = "warning",
    view: str = "v1",
) -> ClearanceObservation:
    return ClearanceObservation(
        view=view,
        fingerprint=fingerprint,
        severity=severity,
        clearance_m=clearance_m,
        height_m=20.0 - clearance_m,
        position_gcs=(1.0, 2.0, 20.0 - clearance_m),
        seen_at=seen_at,
        conductor="A",
    )


# -- migrations ---------------------------------------------------------------------------


def test_migrations_empty_to_head_and_back(backend: str, tmp_path: Path) -> None:
    with empty_database(backend, tmp_path) as url:
        assert migrate.current_revision(url) is None
        migrate.upgrade(url)
        assert migrate.current_revision(url) == migrate.head_revision()
        eng = make_engine(url)
        try:
            assert TABLES <= set(inspect(eng).get_table_names())
            with eng.connect() as conn:
                diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
            assert diffs == [], f"migration and models differ: {diffs}"
        finally:
            eng.dispose()
        migrate.downgrade(url, "base")
        eng = make_engine(url)
        try:
            assert set(inspect(eng).get_table_names()) <= {"alembic_version"}
        finally:
            eng.dispose()
        assert migrate.current_revision(url) is None


def test_alembic_dir_is_found_from_the_package() -> None:
    assert (migrate.alembic_dir() / "versions").is_dir()
    assert migrate.head_revision() == "0004"


# -- engine -------------------------------------------------------------------------------


def test_sqlite_wal_busy_timeout_and_foreign_keys(tmp_path: Path) -> None:
    eng = make_engine(f"sqlite:///{tmp_path / 'p.db'}")
    try:
        with eng.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 5000
    finally:
        eng.dispose()


def test_foreign_keys_enforced(session: Session) -> None:
    session.add(Measurement(cycle_id=999_999, x_gcs=0.0, y_gcs=0.0, z_gcs=0.0, height_m=0.0))
    with pytest.raises(IntegrityError):
        session.flush()


def test_naive_datetime_refused(session: Session) -> None:
    session.add(Cycle(view="v1", started=datetime(2025, 1, 1)))
    with pytest.raises(Exception, match="naive datetime"):
        session.flush()


def test_postgres_url_gets_psycopg_driver() -> None:
    eng = make_engine("postgresql://u@127.0.0.1:1/x")
    assert eng.dialect.driver == "psycopg"
    with pytest.raises(ValueError, match="unsupported"):
        make_engine("mysql://u@h/x")


# -- alarms -------------------------------------------------------------------------------


def test_upsert_dedups_by_fingerprint(session: Session) -> None:
    first = upsert_clearance_alarm(session, _obs(clearance_m=5.0, seen_at=T0))
    again = upsert_clearance_alarm(
        session, _obs(clearance_m=4.2, seen_at=T0 + timedelta(minutes=5), severity="critical")
    )
    later = upsert_clearance_alarm(session, _obs(clearance_m=6.0, seen_at=T0 + timedelta(10)))
    other = upsert_clearance_alarm(session, _obs(fingerprint="v1:clearance:9:9"))
    assert first.id == again.id == later.id != other.id
    assert session.query(Alarm).count() == 2
    assert later.count == 3
    assert later.min_clearance_m == pytest.approx(4.2)
    assert later.height_m == pytest.approx(15.8)  # from the worst sighting
    assert later.severity == "critical"
    assert later.first_seen == T0
    assert later.last_seen == T0 + timedelta(10)
    assert later.active and not later.acknowledged


def test_open_fingerprint_is_unique_in_the_database(session: Session) -> None:
    fields = {"kind": "clearance", "view": "v1", "severity": "notice"}
    session.add(Alarm(fingerprint="dup", first_seen=T0, last_seen=T0, **fields))
    session.add(Alarm(fingerprint="dup", first_seen=T0, last_seen=T0, **fields))
    with pytest.raises(IntegrityError):
        session.flush()


def test_resolve_after_n_clear_cycles_and_recurrence(session: Session) -> None:
    gone = upsert_clearance_alarm(session, _obs(fingerprint="v1:gone"))
    stays = upsert_clearance_alarm(session, _obs(fingerprint="v1:stays"))
    elsewhere = upsert_clearance_alarm(session, _obs(fingerprint="v2:x", view="v2"))
    assert record_clear_cycle(session, "v1", {"v1:stays"}, resolve_after_n=3) == []
    assert record_clear_cycle(session, "v1", {"v1:stays"}, resolve_after_n=3) == []
    assert gone.clear_cycles == 2 and gone.active
    resolved = record_clear_cycle(session, "v1", ["v1:stays"], resolve_after_n=3, at=T0)
    assert resolved == [gone]
    assert not gone.active and gone.resolved_at == T0
    assert stays.active and stays.clear_cycles == 0
    assert elsewhere.active and elsewhere.clear_cycles == 0
    # A sighting after resolution opens a new alarm; the old one stays returned-to-normal.
    recurred = upsert_clearance_alarm(session, _obs(fingerprint="v1:gone"))
    assert recurred.id != gone.id and recurred.count == 1 and not gone.active


def test_sighting_resets_clear_cycles(session: Session) -> None:
    alarm = upsert_clearance_alarm(session, _obs())
    record_clear_cycle(session, "v1", set(), resolve_after_n=2)
    upsert_clearance_alarm(session, _obs())
    assert alarm.clear_cycles == 0
    record_clear_cycle(session, "v1", set(), resolve_after_n=2)
    assert alarm.active


def test_ack_records_who_when_comment(session: Session) -> None:
    alarm = upsert_clearance_alarm(session, _obs())
    when = T0 + timedelta(hours=1)
    acknowledge(session, alarm.id, "op-anna", "crew dispatched", at=when)
    acknowledge(session, alarm.id, "op-bob", "second ack is ignored")
    session.expire_all()
    row = session.get(Alarm, alarm.id)
    assert row is not None
    assert (row.acknowledged, row.acked_by, row.acked_at, row.ack_comment) == (
        True,
        "op-anna",
        when,
        "crew dispatched",
    )
    assert row.active  # acknowledged is a separate dimension from active
    audits = session.query(Audit).filter_by(action="alarm.ack").all()
    assert [(a.who, a.target) for a in audits] == [("op-anna", f"alarm:{alarm.id}")]
    with pytest.raises(AlarmNotFound):
        acknowledge(session, 987_654, "op", "none")


def test_get_alarm_with_measurement_history(session: Session) -> None:
    cycle = Cycle(view="v1", started=T0, state="done", skew_s=0.01, stage_timings_s={"pair": 0.1})
    session.add(cycle)
    session.flush()
    alarm = None
    for i, c in enumerate([5.0, 4.5]):
        m = Measurement(
            cycle_id=cycle.id, x_gcs=1.0, y_gcs=2.0, z_gcs=15.0, height_m=15.0, clearance_m=c
        )
        session.add(m)
        session.flush()
        obs = _obs(clearance_m=c, seen_at=T0 + timedelta(minutes=i))
        alarm = upsert_clearance_alarm(
            session, ClearanceObservation(**{**_asdict(obs), "measurement_id": m.id})
        )
    assert alarm is not None
    session.expire_all()
    detail = get_alarm(session, alarm.id)
    assert detail is not None
    assert [m.clearance_m for m in detail.measurements] == [5.0, 4.5]
    assert detail.position_gcs == (1.0, 2.0, 15.5)
    assert get_alarm(session, 987_654) is None


def _asdict(obs: ClearanceObservation) -> dict[str, object]:
    return {name: getattr(obs, name) for name in ClearanceObservation.__slots__}


def test_device_alarm_kind(session: Session) -> None:
    a = upsert_device_alarm(session, "v1", "camera_offline", "critical", "left offline", T0)
    b = upsert_device_alarm(session, "v1", "camera_offline", "critical", "still", T0)
    assert a.id == b.id and b.kind == "device" and b.count == 2
    assert record_clear_cycle(session, "v1", set(), resolve_after_n=1) == []  # not clearance


def test_fingerprint_cells() -> None:
    assert clearance_fingerprint("v", 0.1, 0.1) == clearance_fingerprint("v", 1.9, 1.9)
    assert clearance_fingerprint("v", 0.1, 0.1) != clearance_fingerprint("v", 2.1, 0.1)
    assert clearance_fingerprint("v", 0.1, 0.1) != clearance_fingerprint("w", 0.1, 0.1)


# -- keyset pagination ----------------------------------------------------------------------


def _seed(session: Session, n: int, start: datetime = T0) -> list[Alarm]:
    alarms = []
    for i in range(n):
        obs = _obs(
            fingerprint=f"seed:{start.isoformat()}:{i}",
            seen_at=start + timedelta(minutes=i // 2),  # pairs share last_seen: id breaks ties
            severity=("notice", "warning", "critical")[i % 3],
            view=f"v{i % 2}",
        )
        alarms.append(upsert_clearance_alarm(session, obs))
    return alarms


def _all_pages(
    session: Session, filters: AlarmFilters, limit: int, cursor: str | None = None
) -> list[int]:
    ids: list[int] = []
    while True:
        page = list_alarms(session, filters, limit, cursor, KEY)
        ids += [a.id for a in page.items]
        if page.next_cursor is None:
            return ids
        cursor = page.next_cursor


def _newest_first(alarms: list[Alarm]) -> list[int]:
    return [a.id for a in sorted(alarms, key=lambda a: (a.last_seen, a.id), reverse=True)]


def test_keyset_pagination_newest_first(session: Session) -> None:
    alarms = _seed(session, 23)
    assert _all_pages(session, AlarmFilters(), limit=5) == _newest_first(alarms)
    assert _all_pages(session, AlarmFilters(), limit=23) == _newest_first(alarms)


def test_keyset_pagination_with_filters(session: Session) -> None:
    alarms = _seed(session, 30)
    acknowledge(session, alarms[3].id, "op", "seen")
    record_clear_cycle(session, "v1", set(), resolve_after_n=1)  # resolves every odd i
    cases = [
        (AlarmFilters(view="v0"), lambda a: a.view == "v0"),
        (AlarmFilters(severity="critical"), lambda a: a.severity == "critical"),
        (AlarmFilters(active=True), lambda a: a.active),
        (AlarmFilters(active=False, kind="clearance"), lambda a: not a.active),
        (AlarmFilters(acknowledged=True), lambda a: a.acknowledged),
        (AlarmFilters(kind="device"), lambda a: a.kind == "device"),
        (
            AlarmFilters(since=T0 + timedelta(minutes=5), until=T0 + timedelta(minutes=9)),
            lambda a: T0 + timedelta(minutes=5) <= a.last_seen <= T0 + timedelta(minutes=9),
        ),
    ]
    for filters, keep in cases:
        expected = _newest_first([a for a in alarms if keep(a)])
        assert _all_pages(session, filters, limit=4) == expected, filters


def test_keyset_pagination_stable_under_inserts(session: Session) -> None:
    alarms = _seed(session, 20)
    expected = _newest_first(alarms)
    page = list_alarms(session, AlarmFilters(), 7, None, KEY)
    assert [a.id for a in page.items] == expected[:7]
    _seed(session, 10, start=T0 + timedelta(days=1))  # newer alarms arrive meanwhile
    rest = _all_pages(session, AlarmFilters(), limit=7, cursor=page.next_cursor)
    assert rest == expected[7:]


def test_tampered_cursor_rejected(session: Session) -> None:
    _seed(session, 4)
    cursor = list_alarms(session, AlarmFilters(), 2, None, KEY).next_cursor
    assert cursor is not None
    payload, mac = cursor.split(".")
    forged = ("A" if payload[0] != "A" else "B") + payload[1:] + "." + mac
    for bad in [forged, cursor + "x", "garbage", "", cursor.replace(".", "")]:
        with pytest.raises(ValueError):
            list_alarms(session, AlarmFilters(), 2, bad, KEY)
    with pytest.raises(ValueError):
        list_alarms(session, AlarmFilters(), 2, cursor, b"another key")
    with pytest.raises(ValueError):
        list_alarms(session, AlarmFilters(), 0, None, KEY)


# -- calibrations ---------------------------------------------------------------------------


def test_at_most_one_active_calibration_per_view(session: Session) -> None:
    def cal(view: str, active: bool) -> Calibration:
        return Calibration(view=view, method="resection", document={"format": "x"}, active=active)

    session.add_all([cal("v1", True), cal("v1", False), cal("v1", False), cal("v2", True)])
    session.flush()
    with pytest.raises(IntegrityError), session.begin_nested():
        session.add(cal("v1", True))
    active = session.query(Calibration).filter_by(view="v1", active=True).count()
    assert active == 1
