"""Store and forward: a cycle's results as one report, written now or queued for the database.

A cycle hands `StoreAndForward.write` a `CycleReport`: everything its final transaction
writes (measurements, clearance alarm upserts, the clear-cycle count, device alarms opened
and resolved, the cycle row). When the database answers and nothing older is queued, the
report is applied at once, in one transaction. When the database is unreachable (connection
refused or lost, the SQLite file locked past its busy timeout), the report goes to the
on-disk `Spool` instead, and `drain` applies the queued reports in order, each in its own
transaction, when the database is back. Reports carrying alarms are never dropped from a
full spool.

A report names the running cycle row it belongs to, or none when the database was already
away as the cycle started (the row is then created when the report is applied). Applying is
idempotent: a report whose row is finished already, or whose uid is stored, is skipped, so
a crash between a commit and the file's removal does not write it twice.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.storage import alarms as alarm_store
from towerwatch.storage import cycles as cycle_store
from towerwatch.storage.models import Cycle
from towerwatch.storage.spool import Spool, SpoolStats

logger = logging.getLogger(__name__)

FORMAT = "towerwatch.cycle-report/1"


def database_unavailable(exc: BaseException) -> bool:
    """Whether an error means the database cannot be reached now (worth queueing and retrying),
    as opposed to a bug or a constraint that retrying would not fix."""
    if isinstance(exc, OperationalError | InterfaceError):
        return True
    return isinstance(exc, DBAPIError) and bool(exc.connection_invalidated)


@dataclass(frozen=True)
class DeviceAlarmRecord:
    """A device alarm a cycle opens or refreshes."""

    code: str
    severity: str
    message: str


@dataclass(frozen=True)
class ObservedAlarm:
    """A clearance alarm upsert, and which of the report's measurements is its worst point."""

    observation: alarm_store.ClearanceObservation
    measurement_index: int | None = None


@dataclass(frozen=True)
class CycleReport:
    """Everything one cycle writes at its end."""

    view: str
    started: datetime
    trigger: str
    calibration_id: int | None
    cycle_id: int | None  # the running row opened at the start; None: created when applied
    record: cycle_store.CycleRecord
    at: datetime  # when the cycle decided (clear counts, device alarms)
    measurements: tuple[cycle_store.MeasurementRecord, ...] = ()
    alarms: tuple[ObservedAlarm, ...] = ()
    clear_evaluated: bool = False  # the cycle looked: count it clear for alarms not seen
    fingerprints_seen: tuple[str, ...] = ()
    resolve_after_n: int = 3
    device_alarms: tuple[DeviceAlarmRecord, ...] = ()
    resolved_device_codes: tuple[str, ...] = ()
    uid: str = field(default_factory=lambda: str(uuid.uuid4()))

    @property
    def carries_alarms(self) -> bool:
        """Whether the report opens or refreshes an alarm (such reports are never dropped)."""
        return bool(self.alarms or self.device_alarms)


# -- JSON -----------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _typed(cls: type[Any], data: Any) -> Any:
    """A dataclass of `cls` from `_plain` output (datetimes and tuples restored by annotation)."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, kind = data[f.name], str(f.type)
        if value is None:
            kwargs[f.name] = None
        elif kind.startswith("datetime"):
            kwargs[f.name] = datetime.fromisoformat(value)
        elif kind.startswith("tuple") and isinstance(value, list):
            kwargs[f.name] = tuple(value)
        else:
            kwargs[f.name] = value
    return cls(**kwargs)


def report_to_dict(report: CycleReport) -> dict[str, Any]:
    """The report as JSON-able data."""
    body: dict[str, Any] = _plain(report)
    body["format"] = FORMAT
    return body


def report_from_dict(data: dict[str, Any]) -> CycleReport:
    """A report from `report_to_dict` output; ValueError/TypeError/KeyError when malformed."""
    if data.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} record (format {data.get('format')!r})")
    return CycleReport(
        view=data["view"],
        started=datetime.fromisoformat(data["started"]),
        trigger=data["trigger"],
        calibration_id=data["calibration_id"],
        cycle_id=data["cycle_id"],
        record=_typed(cycle_store.CycleRecord, data["record"]),
        at=datetime.fromisoformat(data["at"]),
        measurements=tuple(
            _typed(cycle_store.MeasurementRecord, m) for m in data.get("measurements", ())
        ),
        alarms=tuple(
            ObservedAlarm(
                _typed(alarm_store.ClearanceObservation, a["observation"]),
                a.get("measurement_index"),
            )
            for a in data.get("alarms", ())
        ),
        clear_evaluated=bool(data.get("clear_evaluated", False)),
        fingerprints_seen=tuple(data.get("fingerprints_seen", ())),
        resolve_after_n=int(data.get("resolve_after_n", 3)),
        device_alarms=tuple(_typed(DeviceAlarmRecord, d) for d in data.get("device_alarms", ())),
        resolved_device_codes=tuple(data.get("resolved_device_codes", ())),
        uid=str(data["uid"]),
    )


# -- applying -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Applied:
    """What applying a report wrote (nothing when it had been applied already)."""

    cycle_id: int
    alarms_raised: tuple[int, ...]
    alarms_resolved: tuple[int, ...]
    already: bool = False


def _cycle_row(session: Session, report: CycleReport) -> tuple[Cycle | None, bool]:
    """(the running row to finish, already applied?)."""
    done = session.scalars(select(Cycle).where(Cycle.report_uid == report.uid)).first()
    if done is not None:
        return done, True
    if report.cycle_id is not None:
        row = session.get(Cycle, report.cycle_id, with_for_update=True, populate_existing=True)
        if row is not None and row.state == "done":
            return row, True
        if row is not None:
            # A restart while the report waited marked it interrupted: the report is the truth.
            row.state = "running"
            return row, False
    row = cycle_store.start_cycle(
        session, report.view, report.calibration_id, report.started, report.trigger
    )
    return row, False


def apply_report(session: Session, report: CycleReport) -> Applied:
    """Write a report in the caller's transaction (not committed here)."""
    row, already = _cycle_row(session, report)
    assert row is not None
    if already:
        return Applied(row.id, (), (), already=True)
    row.report_uid = report.uid
    cycle_id = row.id
    measurement_ids = [
        cycle_store.add_measurement(session, cycle_id, m).id for m in report.measurements
    ]
    raised: list[int] = []
    resolved: list[int] = []
    for a in report.alarms:
        mid = measurement_ids[a.measurement_index] if a.measurement_index is not None else None
        obs = dataclasses.replace(a.observation, measurement_id=mid)
        raised.append(alarm_store.upsert_clearance_alarm(session, obs).id)
    if report.clear_evaluated:
        back = alarm_store.record_clear_cycle(
            session, report.view, report.fingerprints_seen, report.resolve_after_n, at=report.at
        )
        resolved += [alarm.id for alarm in back]
    for d in report.device_alarms:
        raised.append(
            alarm_store.upsert_device_alarm(
                session, report.view, d.code, d.severity, d.message, report.at
            ).id
        )
    for code in report.resolved_device_codes:
        back_dev = alarm_store.resolve_device_alarm(session, report.view, code, report.at)
        if back_dev is not None:
            resolved.append(back_dev.id)
    cycle_store.finish_cycle(session, cycle_id, report.record)
    return Applied(cycle_id, tuple(raised), tuple(resolved))


# -- the writer -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Written:
    """The outcome of `StoreAndForward.write`: stored now (with its ids) or queued."""

    applied: Applied | None  # None: queued on disk
    queued: bool


@dataclass(frozen=True)
class DrainResult:
    """What one `drain` did."""

    applied: int
    rejected: int
    remaining: int
    stopped_by: str | None  # why it stopped early (the database error), None when done


class StoreAndForward:
    """Writes reports to the database, or to the spool while the database is away."""

    def __init__(self, session_factory: sessionmaker[Session], spool: Spool | None) -> None:
        self.session_factory = session_factory
        self.spool = spool
        self._lock = threading.Lock()  # one writer at a time keeps the order

    def _apply(self, report: CycleReport) -> Applied:
        with self.session_factory() as session:
            applied = apply_report(session, report)
            session.commit()
            return applied

    def write(self, report: CycleReport) -> Written:
        """Apply now, or queue when the database is away (or older reports still wait)."""
        with self._lock:
            if self.spool is None:
                return Written(self._apply(report), queued=False)
            if len(self.spool) and self._drain_locked().remaining:
                self._queue(report, "older reports are still queued")
                return Written(None, queued=True)
            try:
                return Written(self._apply(report), queued=False)
            except Exception as exc:
                if not database_unavailable(exc):
                    raise
                self._queue(report, f"database unavailable: {_one_line(exc)}")
                return Written(None, queued=True)

    def _queue(self, report: CycleReport, why: str) -> None:
        assert self.spool is not None
        kept = self.spool.append(report_to_dict(report), keep=report.carries_alarms)
        logger.warning(
            "view %s: cycle report %s %s (%s)",
            report.view,
            report.uid,
            "queued on disk" if kept else "dropped: spool full",
            why,
        )

    def drain(self) -> DrainResult:
        """Apply queued reports in order until the spool is empty or the database fails."""
        with self._lock:
            return self._drain_locked()

    def _drain_locked(self) -> DrainResult:
        if self.spool is None:
            return DrainResult(0, 0, 0, None)
        applied = rejected = 0
        for item in self.spool.items():
            try:
                report = report_from_dict(item.body)
            except (KeyError, TypeError, ValueError) as exc:
                self.spool.reject(item.path, f"malformed report: {exc}")
                rejected += 1
                continue
            try:
                self._apply(report)
            except Exception as exc:
                if database_unavailable(exc):
                    return DrainResult(applied, rejected, len(self.spool), _one_line(exc))
                self.spool.reject(item.path, f"cannot be applied: {_one_line(exc)}")
                rejected += 1
                continue
            self.spool.remove(item)
            applied += 1
        if applied:
            logger.info("spool: %d queued cycle report(s) written to the database", applied)
        return DrainResult(applied, rejected, len(self.spool), None)

    def stats(self) -> SpoolStats | None:
        """The spool's figures (None without a spool)."""
        return self.spool.stats() if self.spool is not None else None


def _one_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:300]
