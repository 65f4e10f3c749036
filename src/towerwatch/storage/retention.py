"""Retention: delete old cycles and snapshot files, never the evidence of an open alarm.

Paths in the database are relative to the tower's data_dir. Files are only ever deleted
inside data_dir: a path whose directory resolves outside it, or that is itself a symlink, is
refused (logged and counted), and calibration reference frames are never deleted.

:func:`sweep` flushes but never commits. Files are unlinked before the caller commits; if
the transaction then rolls back, rows point at missing files, which every reader tolerates.
Run it on a fresh session: rows deleted in bulk are not refreshed in other sessions.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Literal

from sqlalchemy import ColumnElement, delete, func, select, update
from sqlalchemy.orm import Session

from towerwatch.storage.audit import check_aware, record_audit
from towerwatch.storage.models import Alarm, Calibration, Cycle, Measurement

logger = logging.getLogger(__name__)

SNAPSHOT_DIR = "snapshots"  # monitoring.snapshot writes data_dir/snapshots/<view>/<day>/...
SNAPSHOT_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
MAX_PATH_CHARS = 1024
CHUNK = 500  # ids per IN (...) clause

Removal = Literal["deleted", "missing", "refused"]


class PathEscape(ValueError):
    """A stored path is absolute, climbs with "..", or resolves outside data_dir."""


@dataclass(frozen=True)
class RetentionReport:
    """What one sweep removed (and what it refused to touch)."""

    cycles_deleted: int
    snapshots_deleted: int
    cycles_kept_for_open_alarms: int = 0
    snapshot_paths_cleared: int = 0
    snapshots_refused: int = 0


def relative_data_path(path: str, what: str = "path") -> str:
    """The normalized form of a path relative to data_dir; PathEscape if it could escape.

    >>> relative_data_path("snapshots//v1/./cycle-7.jpg")
    'snapshots/v1/cycle-7.jpg'
    >>> relative_data_path("../etc/passwd")
    Traceback (most recent call last):
    ...
    towerwatch.storage.retention.PathEscape: path '../etc/passwd' must not contain '..'
    """
    if not isinstance(path, str) or not path.strip():
        raise PathEscape(f"{what} must be a non-empty relative path, got {path!r}")
    if len(path) > MAX_PATH_CHARS or "\x00" in path:
        raise PathEscape(f"{what} is too long or contains NUL")
    windows = PureWindowsPath(path)
    if PurePosixPath(path).is_absolute() or windows.drive or windows.root:
        raise PathEscape(f"{what} {path!r} must be relative to data_dir, not absolute")
    if ".." in path.replace("\\", "/").split("/"):
        raise PathEscape(f"{what} {path!r} must not contain '..'")
    normalized = PurePosixPath(path).as_posix()
    if normalized in ("", "."):
        raise PathEscape(f"{what} {path!r} names data_dir itself, not a file in it")
    return normalized


def resolve_data_path(data_dir: Path, path: str) -> Path:
    """The absolute path of a stored relative path, refused (PathEscape) outside data_dir."""
    root = Path(data_dir).resolve()
    resolved = (root / relative_data_path(path)).resolve()
    if not resolved.is_relative_to(root):
        raise PathEscape(f"path {path!r} resolves to {resolved}, outside data_dir {root}")
    return resolved


def _remove_file(root: Path, rel: str) -> Removal:
    """Unlink one file inside root without following a symlink anywhere."""
    try:
        relative = relative_data_path(rel)
    except PathEscape as exc:
        logger.warning("retention: refused %r: %s", rel, exc)
        return "refused"
    candidate = root / relative
    parent = candidate.parent.resolve()
    if not parent.is_relative_to(root):
        logger.warning("retention: refused %s: its directory resolves outside %s", rel, root)
        return "refused"
    target = parent / candidate.name
    if target.is_symlink():
        logger.warning("retention: refused %s: a symlink (never deleted through)", rel)
        return "refused"
    if not target.exists():
        return "missing"
    if not target.is_file():
        logger.warning("retention: refused %s: not a regular file", rel)
        return "refused"
    try:
        target.unlink()
    except FileNotFoundError:
        return "missing"
    return "deleted"


def _chunks(items: Sequence[Any]) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), CHUNK):
        yield items[start : start + CHUNK]


def _open_alarm_evidence() -> ColumnElement[bool]:
    """SQL: the (correlated) cycle has a measurement linked to a still-active alarm."""
    return (
        select(Measurement.id)
        .join(Alarm, Measurement.alarm_id == Alarm.id)
        .where(Measurement.cycle_id == Cycle.id, Alarm.active.is_(True))
        .exists()
    )


def _normal(path: str) -> str | None:
    """A stored path in its normalized form (the key files are compared by), None if invalid."""
    try:
        return relative_data_path(path)
    except PathEscape:
        return None


def _surviving_paths(session: Session, keep: Mapping[str, ColumnElement[bool]]) -> set[str]:
    """The normalized paths every row that keeps its reference points at (and calibrations')."""
    statements = [
        select(Cycle.snapshot_path).where(Cycle.snapshot_path.is_not(None), keep["cycle"]),
        select(Alarm.snapshot_path).where(Alarm.snapshot_path.is_not(None), keep["alarm"]),
        select(Calibration.reference_left_path).where(Calibration.reference_left_path.is_not(None)),
        select(Calibration.reference_right_path).where(
            Calibration.reference_right_path.is_not(None)
        ),
    ]
    # Compared in normalized form, so "snapshots//a.jpg" still protects "snapshots/a.jpg".
    found: set[str] = set()
    for stmt in statements:
        for path in session.scalars(stmt.distinct()):
            normal = _normal(str(path))
            if normal is not None:
                found.add(normal)
    return found


def _old_files(directory: Path, cutoff: datetime) -> Iterator[Path]:
    """Regular files (snapshots and temp leftovers) under directory not modified since cutoff."""
    limit_s = cutoff.timestamp()
    for dirpath, _dirnames, filenames in os.walk(directory, followlinks=False):
        for name in filenames:
            path = Path(dirpath) / name
            if not (name.lower().endswith(SNAPSHOT_SUFFIXES) or name.startswith(".")):
                continue
            try:
                info = path.lstat()
            except FileNotFoundError:
                continue
            if path.is_symlink() or not path.is_file():
                continue
            if info.st_mtime < limit_s:
                yield path


def _prune_empty_dirs(directory: Path) -> None:
    """Remove empty day/view directories below the snapshot directory (not itself)."""
    for dirpath, _dirnames, _filenames in os.walk(directory, topdown=False, followlinks=False):
        path = Path(dirpath)
        if path == directory or path.is_symlink():
            continue
        try:
            path.rmdir()
        except OSError:
            pass  # not empty (or vanished): nothing to prune


def sweep(
    session: Session,
    data_dir: Path,
    now: datetime,
    cycle_days: int,
    snapshot_days: int,
    *,
    snapshot_dir: str = SNAPSHOT_DIR,
    who: str = "retention",
) -> RetentionReport:
    """Delete cycles older than cycle_days and snapshots older than snapshot_days, keeping
    everything an active alarm depends on; writes an audit row "retention.sweep"."""
    check_aware(now, "now")
    session.flush()  # the caller's pending rows take part in the selection below
    for name, days in (("cycle_days", cycle_days), ("snapshot_days", snapshot_days)):
        if isinstance(days, bool) or not isinstance(days, int) or days < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {days!r}")
    snapshot_rel = relative_data_path(snapshot_dir, "snapshot_dir")
    root = Path(data_dir).resolve()
    cycle_cutoff = now - timedelta(days=cycle_days)
    snapshot_cutoff = now - timedelta(days=snapshot_days)
    evidence = _open_alarm_evidence()
    # A cycle's snapshot reference goes when the cycle goes or the snapshot expires.
    cycle_ref_cutoff = max(cycle_cutoff, snapshot_cutoff)
    drop_cycle_ref = (Cycle.started < cycle_ref_cutoff) & ~evidence
    drop_alarm_ref = Alarm.active.is_(False) & (Alarm.last_seen < snapshot_cutoff)
    keep = {"cycle": ~drop_cycle_ref, "alarm": ~drop_alarm_ref}

    doomed_ids = list(
        session.scalars(select(Cycle.id).where(Cycle.started < cycle_cutoff, ~evidence))
    )
    kept_for_alarms = int(
        session.scalar(select(func.count(Cycle.id)).where(Cycle.started < cycle_cutoff, evidence))
        or 0
    )
    cycle_refs = session.execute(
        select(Cycle.id, Cycle.snapshot_path).where(
            Cycle.snapshot_path.is_not(None), drop_cycle_ref
        )
    ).all()
    alarm_refs = session.execute(
        select(Alarm.id, Alarm.snapshot_path).where(
            Alarm.snapshot_path.is_not(None), drop_alarm_ref
        )
    ).all()

    # Files are keyed by their normalized path; an invalid one is refused by _remove_file.
    candidates = {_normal(str(p)) or str(p) for _id, p in (*cycle_refs, *alarm_refs)}
    protected = _surviving_paths(session, keep) if candidates else set()
    outcome: dict[str, Removal] = {}
    for rel in sorted(candidates - protected):
        outcome[rel] = _remove_file(root, rel)
    gone = {rel for rel, result in outcome.items() if result != "refused"}

    def is_gone(path: str | None) -> bool:
        return path is not None and (_normal(path) or path) in gone

    doomed = set(doomed_ids)
    clear_cycles = [cid for cid, path in cycle_refs if is_gone(path) and cid not in doomed]
    for chunk in _chunks(clear_cycles):
        session.execute(
            update(Cycle)
            .where(Cycle.id.in_(chunk))
            .values(snapshot_path=None)
            .execution_options(synchronize_session="fetch")
        )
    clear_alarms = [aid for aid, path in alarm_refs if is_gone(path)]
    for chunk in _chunks(clear_alarms):
        session.execute(
            update(Alarm)
            .where(Alarm.id.in_(chunk))
            .values(snapshot_path=None)
            .execution_options(synchronize_session="fetch")
        )
    cleared = len(clear_cycles) + len(clear_alarms)

    cycles_deleted = 0
    for chunk in _chunks(doomed_ids):
        # Measurements go with their cycle by the FK's ON DELETE CASCADE; the evidence test is
        # repeated so a link made since the select above still protects the cycle.
        result = session.execute(
            delete(Cycle)
            .where(Cycle.id.in_(chunk), ~_open_alarm_evidence())
            .execution_options(synchronize_session="fetch")
        )
        cycles_deleted += int(getattr(result, "rowcount", 0) or 0)
    session.flush()
    # Bulk statements do not refresh rows the session already holds (measurements deleted by
    # the cascade, paths never loaded): let them reload, or raise ObjectDeletedError.
    for obj in list(session.identity_map.values()):
        if isinstance(obj, Cycle | Alarm | Measurement):
            session.expire(obj)

    orphans, orphans_refused = _sweep_orphans(session, root, snapshot_rel, snapshot_cutoff)
    deleted = sum(1 for result in outcome.values() if result == "deleted") + orphans
    refused = sum(1 for result in outcome.values() if result == "refused") + orphans_refused
    report = RetentionReport(
        cycles_deleted=cycles_deleted,
        snapshots_deleted=deleted,
        cycles_kept_for_open_alarms=kept_for_alarms,
        snapshot_paths_cleared=cleared,
        snapshots_refused=refused,
    )
    details: dict[str, Any] = {
        **asdict(report),
        "cycle_cutoff": cycle_cutoff.isoformat(),
        "snapshot_cutoff": snapshot_cutoff.isoformat(),
    }
    record_audit(session, who, "retention.sweep", None, details, at=now)
    logger.info(
        "retention: %d cycle(s) and %d snapshot(s) deleted, %d cycle(s) kept for open alarms,"
        " %d refused",
        cycles_deleted,
        deleted,
        kept_for_alarms,
        refused,
    )
    return report


def _sweep_orphans(
    session: Session, root: Path, snapshot_dir: str, cutoff: datetime
) -> tuple[int, int]:
    """Delete old files under the snapshot directory that no row references; (deleted, refused)."""
    directory = root / snapshot_dir
    if directory.is_symlink() or not directory.is_dir():
        if directory.is_symlink():
            logger.warning("retention: snapshot directory %s is a symlink: not swept", directory)
        return 0, 0
    if not directory.resolve().is_relative_to(root):
        logger.warning("retention: snapshot directory %s resolves outside %s", directory, root)
        return 0, 1
    old = {path.relative_to(root).as_posix(): path for path in _old_files(directory, cutoff)}
    if not old:
        return 0, 0
    everything = {"cycle": Cycle.id.is_not(None), "alarm": Alarm.id.is_not(None)}
    referenced = _surviving_paths(session, everything)
    deleted = refused = 0
    for rel in sorted(set(old) - referenced):
        result = _remove_file(root, rel)
        deleted += result == "deleted"
        refused += result == "refused"
    _prune_empty_dirs(directory)
    return deleted, refused
