"""Calibration storage on SQLite and PostgreSQL: inactive upload, activation swaps the active
one (either id order), the database index allows one active per view, audit rows."""

from __future__ import annotations

import math
import threading
import time
import uuid
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import Engine, delete, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.storage.audit import list_audit, record_audit
from towerwatch.storage.calibrations import (
    CalibrationNotFound,
    activate_calibration,
    active_calibrations,
    add_calibration,
    get_active_calibration,
    get_calibration,
    list_calibrations,
)
from towerwatch.storage.cycles import start_cycle
from towerwatch.storage.models import Audit, Calibration, Cycle

T0 = datetime(2025, 6, 1, 12, 0, tzinfo=UTC)
DOC = {
    "format": "towerwatch.calibration/1",
    "image_size": [1920, 1080],
    "left": {"K": [[5390.0, 0, 960.0], [0, 5390.0, 540.0], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
    "right": {"K": [[5390.0, 0, 960.0], [0, 5390.0, 540.0], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
}
POSES = {"left": {"pan_deg": 12.0, "tilt_deg": -4.5, "zoom": 2.0}, "right": {"pan_deg": 11.0}}


def _add(session: Session, view: str = "v1", minutes: int = 0) -> Calibration:
    return add_calibration(
        session, view, DOC, "resection", 0.42, "admin-anna", T0 + timedelta(minutes=minutes)
    )


def _activate(session: Session, cal: Calibration, minutes: int = 60) -> Calibration:
    return activate_calibration(
        session,
        cal.id,
        ptz_poses=POSES,
        reference_left_path=f"calibrations/cal-{cal.id}.left.png",
        reference_right_path=f"calibrations/cal-{cal.id}.right.png",
        who="admin-bob",
        at=T0 + timedelta(minutes=minutes),
    )


def _audit(session: Session, action: str) -> list[Audit]:
    return list(session.scalars(select(Audit).where(Audit.action == action).order_by(Audit.id)))


def test_upload_is_stored_inactive_with_an_audit_row(session: Session) -> None:
    cal = _add(session)
    session.expire_all()
    row = get_calibration(session, cal.id)
    assert row is not None
    assert (row.view, row.method, row.rms_px, row.active, row.created) == (
        "v1",
        "resection",
        0.42,
        False,
        T0,
    )
    assert row.document == DOC
    assert row.activated_at is None and row.reference_left_path is None
    assert get_active_calibration(session, "v1") is None
    [audit] = _audit(session, "calibration.upload")
    assert (audit.who, audit.target, audit.at) == ("admin-anna", f"calibration:{cal.id}", T0)
    assert audit.details == {"view": "v1", "method": "resection", "rms_px": 0.42}


def test_activate_swaps_the_active_one_in_either_order(session: Session) -> None:
    old, new = _add(session, minutes=0), _add(session, minutes=1)
    other_view = _add(session, view="v2", minutes=2)
    _activate(session, other_view)
    _activate(session, old, minutes=10)
    assert get_active_calibration(session, "v1") is old
    # Newer id replaces the older one, then the older one comes back (the update order that
    # would trip the partial unique index on PostgreSQL if both were written in one flush).
    _activate(session, new, minutes=20)
    session.expire_all()
    active = get_active_calibration(session, "v1")
    assert active is not None and active.id == new.id
    _activate(session, old, minutes=30)
    session.expire_all()
    active = get_active_calibration(session, "v1")
    assert active is not None and active.id == old.id
    assert active.activated_at == T0 + timedelta(minutes=30)
    assert active.ptz_poses == POSES
    assert active.reference_left_path == f"calibrations/cal-{old.id}.left.png"
    assert active.reference_right_path == f"calibrations/cal-{old.id}.right.png"
    assert {c.id for c in list_calibrations(session, "v1") if c.active} == {old.id}
    assert {v: c.id for v, c in active_calibrations(session).items()} == {
        "v1": old.id,
        "v2": other_view.id,
    }
    activations = _audit(session, "calibration.activate")
    assert [(a.target, a.details["previous"]) for a in activations if a.details] == [
        (f"calibration:{other_view.id}", []),
        (f"calibration:{old.id}", []),
        (f"calibration:{new.id}", [old.id]),
        (f"calibration:{old.id}", [new.id]),
    ]
    assert all(a.who == "admin-bob" for a in activations)


def test_reactivating_the_active_one_updates_its_poses(session: Session) -> None:
    cal = _add(session)
    _activate(session, cal, minutes=5)
    activate_calibration(
        session,
        cal.id,
        ptz_poses={"left": {"pan_deg": 1.0}},
        reference_left_path="calibrations/again.left.png",
        reference_right_path="calibrations/again.right.png",
        who="admin",
        at=T0 + timedelta(minutes=9),
    )
    session.expire_all()
    active = get_active_calibration(session, "v1")
    assert active is not None and active.id == cal.id
    assert active.ptz_poses == {"left": {"pan_deg": 1.0}}


def test_database_enforces_one_active_per_view(session: Session) -> None:
    a, b = _add(session), _add(session)
    _activate(session, a)
    with pytest.raises(IntegrityError), session.begin_nested():
        session.execute(update(Calibration).where(Calibration.id == b.id).values(active=True))
    session.expire_all()
    assert [c.id for c in list_calibrations(session, "v1") if c.active] == [a.id]


@pytest.mark.parametrize(
    ("left", "message"),
    [
        ("/etc/passwd", "must be relative"),
        ("C:\\towerwatch\\ref.png", "must be relative"),
        ("\\\\server\\share\\ref.png", "must be relative"),
        ("calibrations/../../ref.png", "must not contain"),
        ("..\\ref.png", "must not contain"),
        ("", "non-empty"),
        (".", "names data_dir itself"),
    ],
)
def test_reference_paths_must_stay_relative(session: Session, left: str, message: str) -> None:
    previous, cal = _add(session), _add(session)
    _activate(session, previous)
    with pytest.raises(ValueError, match=message):
        activate_calibration(
            session,
            cal.id,
            ptz_poses=POSES,
            reference_left_path=left,
            reference_right_path="calibrations/ok.right.png",
            who="admin",
            at=T0,
        )
    session.expire_all()
    active = get_active_calibration(session, "v1")
    assert active is not None and active.id == previous.id  # a refusal changes nothing


def test_bad_upload_and_unknown_id_refused(session: Session) -> None:
    for kwargs, message in [
        ({"document": {"K": [math.nan]}}, "not storable as JSON"),
        ({"document": [1, 2]}, "JSON object"),
        ({"rms_px": math.inf}, "rms_px"),
        ({"rms_px": -0.1}, "rms_px"),
        ({"view": ""}, "view"),
        ({"method": ""}, "method"),
        ({"at": datetime(2025, 1, 1)}, "naive"),
        ({"who": ""}, "who"),
    ]:
        args = {
            "view": "v1",
            "document": DOC,
            "method": "resection",
            "rms_px": 0.4,
            "who": "admin",
            "at": T0,
        }
        args.update(kwargs)
        with pytest.raises(ValueError, match=message):
            add_calibration(session, **args)  # type: ignore[arg-type]
    assert list_calibrations(session) == []
    with pytest.raises(CalibrationNotFound):
        _activate(session, Calibration(id=987_654, view="v1"))
    assert get_calibration(session, 987_654) is None


def test_list_newest_first(session: Session) -> None:
    cals = [_add(session, view=f"v{i % 2}", minutes=m) for i, m in enumerate([5, 1, 9, 3])]
    by_created = sorted(cals, key=lambda c: c.created, reverse=True)
    assert [c.id for c in list_calibrations(session)] == [c.id for c in by_created]
    assert [c.id for c in list_calibrations(session, "v0")] == [cals[2].id, cals[0].id]


def test_cycle_keeps_its_calibration_link(session: Session) -> None:
    cal = _add(session)
    cycle = start_cycle(session, "v1", cal.id, T0)
    session.expire_all()
    row = session.get(Cycle, cycle.id)
    assert row is not None and row.calibration_id == cal.id


def test_record_audit_and_list(session: Session) -> None:
    record_audit(session, "admin", "apikey.create", "apikey:3", {"role": "viewer"}, at=T0)
    record_audit(session, "admin", "apikey.create", "apikey:4", at=T0 + timedelta(seconds=1))
    later = record_audit(session, "ops", "cycle.run", "view:v1")
    assert later.at > T0 and later.at.tzinfo is not None
    rows = list_audit(session, action="apikey.create")
    assert [(r.target, r.details) for r in rows] == [
        ("apikey:4", None),
        ("apikey:3", {"role": "viewer"}),
    ]
    for args, message in [
        (("", "x.y", None), "who"),
        (("me", "", None), "action"),
        (("me", "x" * 65, None), "action"),
        (("me", "x.y", "t" * 257), "target"),
    ]:
        with pytest.raises(ValueError, match=message):
            record_audit(session, *args)
    with pytest.raises(ValueError, match="not storable"):
        record_audit(session, "me", "x.y", None, {"bad": {1, 2}})


def test_concurrent_activations_queue_instead_of_failing(backend: str, engine: Engine) -> None:
    """Two admins activating two calibrations of one view at once: the second waits, wins."""
    if backend != "postgresql":
        pytest.skip("SQLite serializes writers at the file; row locks are PostgreSQL's")
    view = f"race-{uuid.uuid4().hex[:8]}"
    factory = sessionmaker(bind=engine, expire_on_commit=False)
    with factory.begin() as db:
        first, second = _add(db, view=view), _add(db, view=view)
    errors: list[BaseException] = []

    def activate_second() -> None:
        try:
            with factory.begin() as db:
                _activate(db, second, minutes=2)
        except BaseException as exc:  # handed to the main thread's assert
            errors.append(exc)

    try:
        with factory.begin() as db:
            _activate(db, first, minutes=1)
            worker = threading.Thread(target=activate_second)
            worker.start()
            _wait_until_blocked_on_a_lock(engine)
        worker.join(timeout=60)
        assert not worker.is_alive()
        assert errors == []
        with factory() as db:
            active = get_active_calibration(db, view)
            assert active is not None and active.id == second.id
    finally:
        with factory.begin() as db:
            db.execute(
                delete(Audit).where(
                    Audit.target.in_([f"calibration:{first.id}", f"calibration:{second.id}"])
                )
            )
            db.execute(delete(Calibration).where(Calibration.view == view))


def _wait_until_blocked_on_a_lock(engine: Engine) -> None:
    """Poll pg_stat_activity until another backend waits on a calibrations lock."""
    query = text(
        "SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock'"
        " AND datname = current_database() AND query ILIKE '%calibrations%'"
    )
    deadline = time.monotonic() + 30
    with engine.connect() as conn:
        while True:
            waiting = conn.execute(query).scalar_one()
            conn.rollback()  # a new transaction sees a fresh statistics snapshot
            if waiting:
                return
            if time.monotonic() > deadline:
                pytest.fail("the second activation never waited on the first one's lock")
            time.sleep(0.02)
