"""Cycle storage on SQLite and PostgreSQL: start/finish once, interruption, keyset listing,
last cycle per view, open clearance positions, migration 0001 -> head -> 0001, and 0003 ->
0004 (the preprocess column) -> 0003 around an existing cycle."""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import replace
from datetime import UTC, datetime, timedelta, timezone

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import event, inspect, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from towerwatch.storage import migrate
from towerwatch.storage.alarms import (
    ClearanceObservation,
    open_clearance_positions,
    record_clear_cycle,
    upsert_clearance_alarm,
    upsert_device_alarm,
)
from towerwatch.storage.cycles import (
    CYCLE_OUTCOMES,
    CycleNotFound,
    CycleRecord,
    MeasurementRecord,
    add_measurement,
    finish_cycle,
    get_cycle,
    last_cycle_per_view,
    list_cycles,
    mark_interrupted,
    start_cycle,
)
from towerwatch.storage.engine import make_engine
from towerwatch.storage.models import Base, Cycle, Measurement

T0 = datetime(2025, 6, 1, 12, 0, tzinfo=UTC)


def _record(outcome: str = "clear", finished: datetime = T0 + timedelta(seconds=9)) -> CycleRecord:
    return CycleRecord(
        finished=finished,
        outcome=outcome,
        fault=None if outcome != "device_fault" else "camera_offline: left",
        capture_left_at=T0 + timedelta(seconds=5),
        capture_right_at=T0 + timedelta(seconds=5.012),
        skew_s=0.012,
        ptz_poses={"left": {"pan_deg": 10.5, "tilt_deg": -3.0, "zoom": 1.0}},
        registration_residual_px=0.37,
        stage_timings_s={"ptz": 4.1, "pair": 0.2, "detect": 0.05},
        snapshot_path="snapshots/v1/2025-06-01/cycle-1.jpg",
        detections=2,
        preprocess={
            "left": {
                "frames": 4,
                "used": [0, 1, 3],
                "refused": [{"index": 2, "reason": "shift 60.0 px > 8 px"}],
                "moved": [2],
                "note": None,
            },
            "right": {"frames": 4, "used": [0, 1, 2, 3], "refused": [], "moved": [], "note": None},
        },
    )


def _measurement(
    clearance_m: float | None = 5.5, source: str | None = "baseline"
) -> MeasurementRecord:
    return MeasurementRecord(
        measured_at=T0 + timedelta(seconds=5),
        X_gcs=(3.0, 80.0, 9.5),
        sigma_gcs_m=(0.05, 0.4, 0.06),
        height_m=9.5,
        clearance_m=clearance_m,
        clearance_sigma_m=0.1,
        clearance_vertical_m=5.6,
        clearance_vertical_sigma_m=0.08,
        clearance_horizontal_m=None,
        clearance_horizontal_sigma_m=None,
        conductor="A",
        object_class="crane",
        source=source,
    )


# -- start / finish -----------------------------------------------------------------------


def test_start_then_finish_writes_every_field(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0, trigger="api")
    assert (cycle.state, cycle.trigger, cycle.detections, cycle.outcome) == (
        "running",
        "api",
        0,
        None,
    )
    record = _record("alarm")
    finish_cycle(session, cycle.id, record)
    session.expire_all()
    row = session.get(Cycle, cycle.id)
    assert row is not None
    assert row.state == "done"
    assert row.started == T0
    for name in CycleRecord.__dataclass_fields__:
        assert getattr(row, name) == getattr(record, name), name
    assert row.finished is not None and row.finished.tzinfo is not None


def test_preprocess_is_null_when_off(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    finish_cycle(session, cycle.id, replace(_record(), preprocess=None))
    session.expire_all()
    row = session.get(Cycle, cycle.id)
    assert row is not None and row.preprocess is None


def test_interrupted_outcome_gives_interrupted_state(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    finish_cycle(session, cycle.id, _record("interrupted"))
    assert (cycle.state, cycle.outcome, cycle.trigger) == ("interrupted", "interrupted", "schedule")


def test_a_cycle_is_written_once(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    finish_cycle(session, cycle.id, _record("clear"))
    with pytest.raises(ValueError, match="not running"):
        finish_cycle(session, cycle.id, _record("alarm"))
    assert cycle.outcome == "clear"
    other = start_cycle(session, "v1", None, T0)
    finish_cycle(session, other.id, _record("interrupted"))
    with pytest.raises(ValueError, match="interrupted, not running"):
        finish_cycle(session, other.id, _record("clear"))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"outcome": "exploded"}, "unknown cycle outcome"),
        ({"finished": datetime(2025, 6, 1, 12, 0, 9)}, "naive datetime"),
        ({"skew_s": math.nan}, "skew_s must be finite"),
        ({"registration_residual_px": -1.0}, "registration_residual_px must be >= 0"),
        ({"stage_timings_s": {"pair": math.inf}}, "stage_timings_s"),
        ({"ptz_poses": {"left": {"pan_deg": math.nan}}}, "ptz_poses is not storable"),
        ({"preprocess": {"left": {"frames": object()}}}, "preprocess is not storable"),
        ({"detections": -1}, "detections must be >= 0"),
        ({"snapshot_path": "/var/lib/x.jpg"}, "must be relative"),
        ({"snapshot_path": "snapshots/../../x.jpg"}, "must not contain"),
    ],
)
def test_bad_record_refused_and_cycle_stays_running(
    session: Session, change: dict[str, object], message: str
) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    with pytest.raises(ValueError, match=message):
        finish_cycle(session, cycle.id, replace(_record(), **change))  # type: ignore[arg-type]
    assert cycle.state == "running"


def test_unknown_cycle_and_bad_start(session: Session) -> None:
    with pytest.raises(CycleNotFound):
        finish_cycle(session, 987_654, _record())
    with pytest.raises(CycleNotFound):
        add_measurement(session, 987_654, _measurement())
    with pytest.raises(ValueError, match="unknown cycle trigger"):
        start_cycle(session, "v1", None, T0, trigger="cron")
    with pytest.raises(ValueError, match="naive"):
        start_cycle(session, "v1", None, datetime(2025, 1, 1))
    with pytest.raises(ValueError, match="view"):
        start_cycle(session, "", None, T0)


def test_times_in_other_zones_come_back_as_utc(session: Session) -> None:
    plus2 = timezone(timedelta(hours=2))
    cycle = start_cycle(session, "v1", None, T0.astimezone(plus2))
    finish_cycle(session, cycle.id, _record(finished=(T0 + timedelta(seconds=3)).astimezone(plus2)))
    session.expire_all()
    row = session.get(Cycle, cycle.id)
    assert row is not None and row.started == T0 and row.started.utcoffset() == timedelta(0)


def test_measurements_loaded_with_the_cycle(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    first = add_measurement(session, cycle.id, _measurement(5.5))
    second = add_measurement(session, cycle.id, _measurement(None, source=None))
    finish_cycle(session, cycle.id, _record())
    session.expire_all()
    loaded = get_cycle(session, cycle.id)
    assert loaded is not None
    assert [m.id for m in loaded.measurements] == [first.id, second.id]
    m = loaded.measurements[0]
    assert m.position_gcs == (3.0, 80.0, 9.5)
    assert (m.sigma_x_m, m.sigma_y_m, m.sigma_z_m) == (0.05, 0.4, 0.06)
    assert (m.source, m.object_class, m.conductor, m.clearance_m) == ("baseline", "crane", "A", 5.5)
    assert loaded.measurements[1].clearance_m is None
    assert get_cycle(session, 987_654) is None


def test_bad_measurement_refused(session: Session) -> None:
    cycle = start_cycle(session, "v1", None, T0)
    for bad, message in [
        (replace(_measurement(), X_gcs=(1.0, math.nan, 2.0)), "X_gcs must be finite"),
        (replace(_measurement(), sigma_gcs_m=(0.1, -0.1, 0.1)), "sigma_gcs_m must be >= 0"),
        (replace(_measurement(), height_m=math.inf), "height_m must be finite"),
        (replace(_measurement(), clearance_m=math.nan), "clearance_m must be finite"),
        (replace(_measurement(), X_gcs=(1.0, 2.0)), "3 components"),
    ]:
        with pytest.raises(ValueError, match=message):
            add_measurement(session, cycle.id, bad)
    assert session.scalars(select(Measurement).where(Measurement.cycle_id == cycle.id)).all() == []


def test_mark_interrupted_closes_every_running_cycle(session: Session) -> None:
    running = [start_cycle(session, f"v{i}", None, T0) for i in range(3)]
    done = start_cycle(session, "v1", None, T0)
    finish_cycle(session, done.id, _record("clear"))
    at = T0 + timedelta(hours=1)
    assert mark_interrupted(session, at) == 3
    for cycle in running:
        assert (cycle.state, cycle.outcome, cycle.finished) == ("interrupted", "interrupted", at)
    assert (done.state, done.outcome) == ("done", "clear")
    assert mark_interrupted(session, at) == 0
    with pytest.raises(ValueError, match="not running"):
        finish_cycle(session, running[0].id, _record("clear"))  # its writer is gone


def test_state_check_constraint_still_enforced(session: Session) -> None:
    session.add(Cycle(view="v1", started=T0, state="bogus"))
    with pytest.raises(IntegrityError):
        session.flush()


# -- listing ------------------------------------------------------------------------------


def _seed(session: Session, n: int) -> list[Cycle]:
    cycles = []
    for i in range(n):
        cycle = start_cycle(session, f"v{i % 3}", None, T0 + timedelta(minutes=i))
        if i % 4:
            finish_cycle(session, cycle.id, _record(CYCLE_OUTCOMES[i % 4]))
        cycles.append(cycle)
    return cycles


def _pages(session: Session, view: str | None, limit: int) -> list[int]:
    ids: list[int] = []
    before: int | None = None
    while True:
        page = list_cycles(session, view=view, limit=limit, before_id=before)
        ids += [c.id for c in page]
        if len(page) < limit:
            return ids
        before = page[-1].id


def test_keyset_pages_newest_first(session: Session) -> None:
    cycles = _seed(session, 23)
    newest_first = sorted((c.id for c in cycles), reverse=True)
    assert _pages(session, None, 5) == newest_first
    assert _pages(session, None, 23) == newest_first
    assert _pages(session, "v1", 2) == [c.id for c in reversed(cycles) if c.view == "v1"]
    assert _pages(session, "nope", 5) == []
    assert [c.id for c in list_cycles(session, limit=3)] == newest_first[:3]


def test_page_limits(session: Session) -> None:
    for bad in (0, -1, 501):
        with pytest.raises(ValueError, match="limit"):
            list_cycles(session, limit=bad)
    assert list_cycles(session, limit=500) is not None


def test_list_with_measurements_in_one_query(session: Session) -> None:
    cycles = _seed(session, 4)
    for cycle in cycles:
        add_measurement(session, cycle.id, _measurement())
    session.expire_all()
    statements: list[str] = []
    bind = session.connection()
    listener = lambda *args: statements.append(str(args[2]))  # noqa: E731
    event.listen(bind, "before_cursor_execute", listener)
    try:
        page = list_cycles(session, limit=10, with_measurements=True)
        counts = [len(c.measurements) for c in page]
    finally:
        event.remove(bind, "before_cursor_execute", listener)
    assert counts == [1, 1, 1, 1]
    assert len(statements) == 2  # the cycles, then all their measurements


def test_last_cycle_per_view_in_one_query(session: Session) -> None:
    cycles = _seed(session, 10)
    last_running = start_cycle(session, "v2", None, T0 + timedelta(hours=1))
    session.expire_all()
    statements: list[str] = []
    bind = session.connection()
    listener = lambda *args: statements.append(str(args[2]))  # noqa: E731
    event.listen(bind, "before_cursor_execute", listener)
    try:
        last = last_cycle_per_view(session)
    finally:
        event.remove(bind, "before_cursor_execute", listener)
    assert len(statements) == 1
    expected = {view: max(c.id for c in cycles if c.view == view) for view in ("v0", "v1")}
    assert {view: c.id for view, c in last.items()} == {**expected, "v2": last_running.id}
    finished = last_cycle_per_view(session, finished_only=True)
    newest_done_v2 = max(c.id for c in cycles if c.view == "v2" and c.state != "running")
    assert finished["v2"].id == newest_done_v2 and finished["v2"].state != "running"


# -- open clearance positions -----------------------------------------------------------------


def _obs(fingerprint: str, view: str, x: float, y: float) -> ClearanceObservation:
    return ClearanceObservation(
        view=view,
        fingerprint=fingerprint,
        severity="warning",
        clearance_m=4.0,
        height_m=12.0,
        position_gcs=(x, y, 12.0),
        seen_at=T0,
    )


def test_open_clearance_positions(session: Session) -> None:
    upsert_clearance_alarm(session, _obs("v1:a", "v1", 1.5, 80.0))
    upsert_clearance_alarm(session, _obs("v1:b", "v1", -4.0, 120.0))
    upsert_clearance_alarm(session, _obs("v2:a", "v2", 9.0, 9.0))
    upsert_device_alarm(session, "v1", "camera_offline", "critical", "left offline", T0)
    assert open_clearance_positions(session, "v1") == {
        "v1:a": (1.5, 80.0),
        "v1:b": (-4.0, 120.0),
    }
    record_clear_cycle(session, "v1", {"v1:b"}, resolve_after_n=1)  # resolves v1:a
    assert open_clearance_positions(session, "v1") == {"v1:b": (-4.0, 120.0)}
    assert open_clearance_positions(session, "none") == {}


# -- migration 0001 -> 0002 -> 0001 -----------------------------------------------------------


def _columns(url: str, table: str) -> set[str]:
    eng = make_engine(url)
    try:
        return {c["name"] for c in inspect(eng).get_columns(table)}
    finally:
        eng.dispose()


def test_migrations_0001_to_head_and_back_keep_data(
    fresh_database: Callable[[], AbstractContextManager[str]],
) -> None:
    new_cycle_columns = {"trigger", "snapshot_path", "detections"}
    with fresh_database() as url:
        migrate.upgrade(url, "0001")
        assert not new_cycle_columns & _columns(url, "cycles")
        eng = make_engine(url)
        try:
            with eng.begin() as conn:
                conn.execute(
                    text("INSERT INTO cycles (view, started, state) VALUES ('v1', :t, 'done')"),
                    {"t": T0.replace(tzinfo=None)},
                )
                cycle_id = conn.execute(text("SELECT max(id) FROM cycles")).scalar_one()
                conn.execute(
                    text(
                        "INSERT INTO measurements (cycle_id, measured_at, x_gcs, y_gcs, z_gcs,"
                        " height_m) VALUES (:c, :t, 1, 2, 3, 3)"
                    ),
                    {"c": cycle_id, "t": T0.replace(tzinfo=None)},
                )
        finally:
            eng.dispose()

        migrate.upgrade(url)  # 0002, then 0003 (report_uid)
        assert new_cycle_columns | {"report_uid"} <= _columns(url, "cycles")
        assert "source" in _columns(url, "measurements")
        eng = make_engine(url)
        try:
            with eng.connect() as conn:
                row = conn.execute(text('SELECT "trigger", detections, snapshot_path FROM cycles'))
                assert row.one() == ("schedule", 0, None)  # server defaults filled old rows
                diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
                assert diffs == [], f"migration and models differ: {diffs}"
        finally:
            eng.dispose()

        migrate.downgrade(url, "0001")
        assert migrate.current_revision(url) == "0001"
        assert not (new_cycle_columns | {"report_uid"}) & _columns(url, "cycles")
        assert "source" not in _columns(url, "measurements")
        eng = make_engine(url)
        try:
            with eng.connect() as conn:
                # SQLite must not have copied the table: DROP TABLE would cascade-delete these.
                assert conn.execute(text("SELECT count(*) FROM measurements")).scalar() == 1
                indexes = {i["name"] for i in inspect(conn).get_indexes("cycles")}
                assert "ix_cycles_view_id" not in indexes and "ix_cycles_view_started" in indexes
            with pytest.raises(IntegrityError), eng.begin() as conn:
                conn.execute(
                    text("INSERT INTO cycles (view, started, state) VALUES ('v', :t, 'bogus')"),
                    {"t": T0.replace(tzinfo=None)},
                )
        finally:
            eng.dispose()
        migrate.upgrade(url)
        assert migrate.current_revision(url) == migrate.head_revision()


# -- migration 0003 -> 0004 -> 0003 (cycles.preprocess) ---------------------------------------


def test_migration_0004_adds_preprocess_and_keeps_existing_cycles(
    fresh_database: Callable[[], AbstractContextManager[str]],
) -> None:
    with fresh_database() as url:
        migrate.upgrade(url, "0003")
        assert "preprocess" not in _columns(url, "cycles")
        eng = make_engine(url)
        try:
            with eng.begin() as conn:
                conn.execute(
                    text(
                        "INSERT INTO cycles (view, started, state, outcome, skew_s,"
                        " stage_timings_s, report_uid) VALUES ('v1', :t, 'done', 'clear', 0.01,"
                        " :timings, 'uid-1')"
                    ),
                    {"t": T0.replace(tzinfo=None), "timings": '{"capture": 0.2}'},
                )
                cycle_id = conn.execute(text("SELECT max(id) FROM cycles")).scalar_one()
                conn.execute(
                    text(
                        "INSERT INTO measurements (cycle_id, measured_at, x_gcs, y_gcs, z_gcs,"
                        " height_m) VALUES (:c, :t, 1, 2, 3, 3)"
                    ),
                    {"c": cycle_id, "t": T0.replace(tzinfo=None)},
                )
        finally:
            eng.dispose()

        migrate.upgrade(url, "0004")
        assert migrate.current_revision(url) == "0004"
        assert "preprocess" in _columns(url, "cycles")
        eng = make_engine(url)
        try:
            with Session(eng) as s:
                old = s.get(Cycle, cycle_id)
                assert old is not None
                assert (old.view, old.outcome, old.skew_s, old.report_uid) == (
                    "v1",
                    "clear",
                    0.01,
                    "uid-1",
                )
                assert old.stage_timings_s == {"capture": 0.2} and old.preprocess is None
                assert len(old.measurements) == 1
                # The new column takes a record (JSONB on PostgreSQL).
                new = start_cycle(s, "v1", None, T0)
                finish_cycle(s, new.id, _record())
                s.commit()
                new_id = new.id
            with Session(eng) as s:
                stored = s.get(Cycle, new_id)
                assert stored is not None and stored.preprocess == _record().preprocess
            with eng.connect() as conn:
                diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
                assert diffs == [], f"migration and models differ: {diffs}"
        finally:
            eng.dispose()

        migrate.downgrade(url, "0003")
        assert migrate.current_revision(url) == "0003"
        assert "preprocess" not in _columns(url, "cycles")
        eng = make_engine(url)
        try:
            with eng.connect() as conn:
                rows = conn.execute(text("SELECT id, view, outcome FROM cycles ORDER BY id"))
                assert rows.all() == [(cycle_id, "v1", "clear"), (new_id, "v1", "clear")]
                # SQLite must not have copied the table: DROP TABLE would cascade-delete these.
                assert conn.execute(text("SELECT count(*) FROM measurements")).scalar() == 1
                indexes = {i["name"] for i in inspect(conn).get_indexes("cycles")}
                assert {"ux_cycles_report_uid", "ix_cycles_view_id"} <= indexes
        finally:
            eng.dispose()
        migrate.upgrade(url)
        assert migrate.current_revision(url) == migrate.head_revision()
