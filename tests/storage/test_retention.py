"""Retention sweep on SQLite and PostgreSQL: old cycles and snapshots go, the evidence of an
open alarm and calibration reference frames stay, nothing outside data_dir is touched."""

from __future__ import annotations

import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from towerwatch.storage.alarms import (
    ClearanceObservation,
    record_clear_cycle,
    upsert_clearance_alarm,
)
from towerwatch.storage.calibrations import activate_calibration, add_calibration
from towerwatch.storage.cycles import (
    CycleRecord,
    MeasurementRecord,
    add_measurement,
    finish_cycle,
    start_cycle,
)
from towerwatch.storage.models import Alarm, Audit, Cycle, Measurement
from towerwatch.storage.retention import (
    PathEscape,
    RetentionReport,
    relative_data_path,
    resolve_data_path,
    sweep,
)

NOW = datetime(2025, 9, 9, 3, 0, tzinfo=UTC)
CYCLE_DAYS = 90
SNAPSHOT_DAYS = 30


def _ago(days: float) -> datetime:
    return NOW - timedelta(days=days)


def _file(data_dir: Path, rel: str, mtime: datetime) -> Path:
    path = data_dir / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\xff\xd8 not really a jpeg")
    os.utime(path, (mtime.timestamp(), mtime.timestamp()))
    return path


def _cycle(session: Session, started: datetime, snapshot: str | None, view: str = "v1") -> Cycle:
    cycle = start_cycle(session, view, None, started)
    record = CycleRecord(
        finished=started + timedelta(seconds=8),
        outcome="alarm" if snapshot else "clear",
        fault=None,
        capture_left_at=started,
        capture_right_at=started,
        skew_s=0.0,
        ptz_poses=None,
        registration_residual_px=0.2,
        stage_timings_s={"pair": 0.1},
        snapshot_path=snapshot,
        detections=1,
    )
    return finish_cycle(session, cycle.id, record)


def _measure(session: Session, cycle: Cycle) -> Measurement:
    return add_measurement(
        session,
        cycle.id,
        MeasurementRecord(
            measured_at=cycle.started,
            X_gcs=(2.0, 70.0, 11.0),
            sigma_gcs_m=(0.1, 0.3, 0.1),
            height_m=11.0,
            clearance_m=3.9,
            clearance_sigma_m=0.2,
            clearance_vertical_m=3.9,
            clearance_vertical_sigma_m=0.2,
            clearance_horizontal_m=None,
            clearance_horizontal_sigma_m=None,
            conductor="B",
            object_class="tree",
            source="baseline",
        ),
    )


def _alarm(
    session: Session, fingerprint: str, m: Measurement, seen: datetime, snapshot: str
) -> Alarm:
    return upsert_clearance_alarm(
        session,
        ClearanceObservation(
            view="v1",
            fingerprint=fingerprint,
            severity="critical",
            clearance_m=3.9,
            height_m=11.0,
            position_gcs=(2.0, 70.0, 11.0),
            seen_at=seen,
            conductor="B",
            snapshot_path=snapshot,
            measurement_id=m.id,
        ),
    )


def _sweep(session: Session, data_dir: Path) -> RetentionReport:
    return sweep(session, data_dir, NOW, CYCLE_DAYS, SNAPSHOT_DAYS)


def test_sweep_keeps_open_alarm_evidence_and_deletes_old_rows_and_files(
    session: Session, tmp_path: Path
) -> None:
    data = tmp_path / "data"
    recent = _ago(1)

    # Older than cycle_days: deleted with its measurement and snapshot.
    old = _cycle(session, _ago(100), "snapshots/v1/a/cycle-1.jpg")
    old_m = _measure(session, old)
    f_old = _file(data, "snapshots/v1/a/cycle-1.jpg", _ago(100))
    # Just as old, but its measurement is linked to an alarm that is still active: kept whole.
    evidence = _cycle(session, _ago(100), "snapshots/v1/a/cycle-2.jpg")
    evidence_m = _measure(session, evidence)
    open_alarm = _alarm(session, "v1:open", evidence_m, _ago(100), "snapshots/v1/a/cycle-2.jpg")
    f_evidence = _file(data, "snapshots/v1/a/cycle-2.jpg", _ago(100))
    # Old and linked to an alarm that returned to normal long ago: cycle and snapshot go.
    resolved_cycle = _cycle(session, _ago(95), "snapshots/v1/a/cycle-3.jpg")
    resolved_m = _measure(session, resolved_cycle)
    resolved = _alarm(session, "v1:gone", resolved_m, _ago(95), "snapshots/v1/a/cycle-3.jpg")
    record_clear_cycle(session, "v1", {"v1:open"}, resolve_after_n=1, at=_ago(94))
    f_resolved = _file(data, "snapshots/v1/a/cycle-3.jpg", _ago(95))
    # Younger than cycle_days, older than snapshot_days: the row stays, the snapshot goes,
    # judged by the cycle's time although the file's mtime is recent.
    mid = _cycle(session, _ago(40), "snapshots/v1/b/cycle-4.jpg")
    f_mid = _file(data, "snapshots/v1/b/cycle-4.jpg", recent)
    mid_missing = _cycle(session, _ago(40), "snapshots/v1/b/cycle-5.jpg")  # no file: fine
    # A file shared by an expiring and a fresh row stays for the fresh one.
    shared_old = _cycle(session, _ago(40), "snapshots/v1/shared.jpg")
    shared_new = _cycle(session, recent, "snapshots/v1/shared.jpg")
    f_shared = _file(data, "snapshots/v1/shared.jpg", _ago(40))
    fresh = _cycle(session, recent, "snapshots/v1/c/cycle-6.jpg")
    f_fresh = _file(data, "snapshots/v1/c/cycle-6.jpg", recent)
    # Calibration reference frames are never deleted, however old.
    cal = add_calibration(session, "v1", {"format": "x"}, "resection", 0.3, "admin", _ago(200))
    activate_calibration(
        session,
        cal.id,
        ptz_poses={},
        reference_left_path="calibrations/cal-1.left.png",
        reference_right_path="calibrations/cal-1.right.png",
        who="admin",
        at=_ago(200),
    )
    f_ref = _file(data, "calibrations/cal-1.left.png", _ago(200))
    # Files no row references: old snapshots and temp leftovers go, the rest stays.
    f_orphan = _file(data, "snapshots/v1/d/cycle-99.jpg", _ago(60))
    f_temp = _file(data, "snapshots/v1/d/.cycle-98.jpg.k2j4h1", _ago(60))
    f_orphan_new = _file(data, "snapshots/v1/c/cycle-100.jpg", recent)
    f_notes = _file(data, "snapshots/README.txt", _ago(300))
    f_outside_snapshots = _file(data, "exports/old.jpg", _ago(300))

    old_m_id = old_m.id
    report = _sweep(session, data)

    assert report.cycles_deleted == 2
    assert report.snapshots_deleted == 5  # old, resolved, mid, orphan, temp
    assert report.cycles_kept_for_open_alarms == 1
    assert report.snapshot_paths_cleared == 3  # resolved alarm, mid, mid_missing
    assert report.snapshots_refused == 0

    gone = {old.id, resolved_cycle.id}
    kept = {evidence.id, mid.id, mid_missing.id, shared_old.id, shared_new.id, fresh.id}
    assert set(session.scalars(select(Cycle.id))) == kept
    assert gone.isdisjoint(session.scalars(select(Measurement.cycle_id)))
    assert session.get(Measurement, evidence_m.id) is not None
    assert session.get(Measurement, old_m_id) is None  # the FK cascade removed it
    for path in (f_old, f_resolved, f_mid, f_orphan, f_temp):
        assert not path.exists(), path
    for path in (f_evidence, f_shared, f_fresh, f_ref, f_orphan_new, f_notes, f_outside_snapshots):
        assert path.exists(), path
    assert not (data / "snapshots/v1/d").exists()  # emptied day directory pruned
    assert (data / "snapshots").is_dir()

    def snapshot_of(row: type[Cycle] | type[Alarm], row_id: int) -> str | None:
        return session.scalar(select(row.snapshot_path).where(row.id == row_id))

    assert snapshot_of(Cycle, mid.id) is None
    assert snapshot_of(Cycle, mid_missing.id) is None
    assert snapshot_of(Cycle, shared_old.id) == "snapshots/v1/shared.jpg"
    assert snapshot_of(Cycle, evidence.id) == "snapshots/v1/a/cycle-2.jpg"
    assert snapshot_of(Alarm, open_alarm.id) == "snapshots/v1/a/cycle-2.jpg"
    assert snapshot_of(Alarm, resolved.id) is None
    assert session.get(Alarm, resolved.id) is not None  # alarms are not retention's to delete

    [audit] = session.scalars(select(Audit).where(Audit.action == "retention.sweep")).all()
    assert audit.at == NOW and audit.who == "retention"
    assert audit.details is not None
    assert (audit.details["cycles_deleted"], audit.details["snapshots_deleted"]) == (2, 5)

    # A second sweep finds nothing more to do.
    again = _sweep(session, data)
    assert (again.cycles_deleted, again.snapshots_deleted, again.snapshot_paths_cleared) == (
        0,
        0,
        0,
    )


def test_nothing_outside_data_dir_is_deleted(session: Session, tmp_path: Path) -> None:
    data = tmp_path / "data"
    outside = tmp_path / "outside"
    victims = [_file(outside, name, _ago(300)) for name in ("v1.jpg", "v2.jpg", "v3.jpg")]
    (data / "snapshots").mkdir(parents=True)
    (data / "snapshots/evil").symlink_to(outside, target_is_directory=True)
    (data / "snapshots/link.jpg").symlink_to(victims[1])
    (data / "snapshots/orphan-link.jpg").symlink_to(victims[2])
    os.utime(data / "snapshots/orphan-link.jpg", (0, 0), follow_symlinks=False)
    stored = [
        "snapshots/evil/v1.jpg",  # a directory symlink escaping data_dir
        "snapshots/link.jpg",  # the file itself is a symlink
        "../outside/v1.jpg",  # climbs out
        str(victims[0]),  # absolute
    ]
    for path in stored:
        # Written past the service's validation, as a damaged or hand-edited row would be.
        session.add(Cycle(view="v1", started=_ago(40), state="done", snapshot_path=path))
    session.flush()

    report = _sweep(session, data)

    assert report.snapshots_refused == 4
    assert report.snapshots_deleted == 0
    assert all(path.exists() for path in victims)
    assert (data / "snapshots/link.jpg").is_symlink()
    assert (data / "snapshots/orphan-link.jpg").is_symlink()
    # Refused paths are left in place for someone to look at.
    assert sorted(session.scalars(select(Cycle.snapshot_path))) == sorted(stored)


def test_snapshot_directory_that_is_a_symlink_is_not_swept(
    session: Session, tmp_path: Path
) -> None:
    data, outside = tmp_path / "data", tmp_path / "elsewhere"
    victim = _file(outside, "v1/2025-01-01/cycle-1.jpg", _ago(300))
    data.mkdir()
    (data / "snapshots").symlink_to(outside, target_is_directory=True)
    report = _sweep(session, data)
    assert report.snapshots_deleted == 0
    assert victim.exists()


def test_missing_data_dir_is_fine(session: Session, tmp_path: Path) -> None:
    _cycle(session, _ago(100), "snapshots/v1/gone.jpg")
    report = _sweep(session, tmp_path / "never-created")
    assert (report.cycles_deleted, report.snapshots_deleted) == (1, 0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cycle_days": 0}, "cycle_days"),
        ({"snapshot_days": -3}, "snapshot_days"),
        ({"cycle_days": True}, "cycle_days"),
        ({"now": datetime(2025, 1, 1)}, "naive"),
        ({"snapshot_dir": "../.."}, "snapshot_dir"),
    ],
)
def test_bad_arguments_refused(
    session: Session, tmp_path: Path, kwargs: dict[str, object], message: str
) -> None:
    args: dict[str, object] = {
        "now": NOW,
        "cycle_days": CYCLE_DAYS,
        "snapshot_days": SNAPSHOT_DAYS,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        sweep(session, tmp_path, **args)  # type: ignore[arg-type]
    assert (
        session.scalar(select(func.count(Audit.id)).where(Audit.action == "retention.sweep")) == 0
    )


def test_path_helpers(tmp_path: Path) -> None:
    assert relative_data_path("snapshots/v1/./x.jpg") == "snapshots/v1/x.jpg"
    for bad in ("/abs", "a/../../b", "..", "", "C:/x", "a\x00b"):
        with pytest.raises(PathEscape):
            relative_data_path(bad)
    (tmp_path / "out").mkdir()
    (tmp_path / "data").mkdir()
    (tmp_path / "data/link").symlink_to(tmp_path / "out", target_is_directory=True)
    assert resolve_data_path(tmp_path / "data", "a/b.jpg") == (tmp_path / "data/a/b.jpg").resolve()
    with pytest.raises(PathEscape, match="outside data_dir"):
        resolve_data_path(tmp_path / "data", "link/x.jpg")


def test_paths_are_compared_normalized(session: Session, tmp_path: Path) -> None:
    data = tmp_path / "data"
    # An old cycle and an open alarm name one file in two spellings: the file stays.
    _cycle(session, _ago(40), "snapshots/v1/x.jpg")
    m = _measure(session, _cycle(session, recent := _ago(1), None))
    alarm = _alarm(session, "v1:spelled", m, recent, "placeholder.jpg")
    alarm.snapshot_path = "snapshots//v1/./x.jpg"  # a hand-edited row, say
    kept = _file(data, "snapshots/v1/x.jpg", _ago(40))
    # An old file only the open alarm names, in another spelling, survives the orphan pass.
    alarm2 = _alarm(session, "v1:orphan", m, recent, "placeholder.jpg")
    alarm2.snapshot_path = "./snapshots/v1/y.jpg"
    kept_orphan = _file(data, "snapshots/v1/y.jpg", _ago(60))
    session.flush()
    report = _sweep(session, data)
    assert kept.exists() and kept_orphan.exists()
    assert report.snapshots_deleted == 0
