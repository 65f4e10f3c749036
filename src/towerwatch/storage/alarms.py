"""Alarm service functions over a session: upsert, clear cycles, ack, keyset listing.

The functions flush but never commit: the caller owns the transaction (one per cycle or
request).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import and_, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, selectinload

from towerwatch.storage.models import SEVERITIES, Alarm, Audit, Measurement, utcnow

logger = logging.getLogger(__name__)

MAX_PAGE = 500
_SEVERITY_RANK = {name: rank for rank, name in enumerate(SEVERITIES)}


class AlarmNotFound(LookupError):
    """No alarm has the given id."""


@dataclass(frozen=True, slots=True)
class ClearanceObservation:
    """One cycle's sighting of an encroaching object (GCS metres)."""

    view: str
    fingerprint: str
    severity: str
    clearance_m: float
    height_m: float
    position_gcs: tuple[float, float, float]
    seen_at: datetime
    conductor: str | None = None
    snapshot_path: str | None = None
    measurement_id: int | None = None


@dataclass(frozen=True, slots=True)
class AlarmFilters:
    """Filters of the alarm list; None means "any".

    ``since``/``until`` select alarms whose [first_seen, last_seen] span overlaps the window.
    """

    kind: str | None = None
    active: bool | None = None
    acknowledged: bool | None = None
    severity: str | None = None
    view: str | None = None
    since: datetime | None = None
    until: datetime | None = None


@dataclass(frozen=True, slots=True)
class AlarmPage:
    """One page of alarms, newest first, and the cursor of the next page (or None)."""

    items: list[Alarm]
    next_cursor: str | None


def clearance_fingerprint(view: str, x_gcs: float, y_gcs: float, cell_m: float = 2.0) -> str:
    """Fingerprint of a clearance alarm: the view and the GCS ground cell of the object.

    >>> clearance_fingerprint("span12", 3.9, -0.5, cell_m=2.0)
    'span12:clearance:1:-1'
    """
    if not cell_m > 0:
        raise ValueError(f"cell_m must be positive, got {cell_m}")
    return f"{view}:clearance:{math.floor(x_gcs / cell_m)}:{math.floor(y_gcs / cell_m)}"


def _open_alarm(session: Session, fingerprint: str) -> Alarm | None:
    stmt = select(Alarm).where(Alarm.fingerprint == fingerprint, Alarm.active.is_(True))
    return session.scalars(stmt.with_for_update()).one_or_none()


def _apply(alarm: Alarm, dto: ClearanceObservation) -> None:
    alarm.last_seen = max(alarm.last_seen, dto.seen_at)
    alarm.count += 1
    alarm.clear_cycles = 0
    if _SEVERITY_RANK[dto.severity] > _SEVERITY_RANK[alarm.severity]:
        alarm.severity = dto.severity
    if alarm.min_clearance_m is None or dto.clearance_m <= alarm.min_clearance_m:
        alarm.min_clearance_m = dto.clearance_m
        alarm.x_gcs, alarm.y_gcs, alarm.z_gcs = dto.position_gcs
        alarm.height_m = dto.height_m
        alarm.conductor = dto.conductor
        if dto.snapshot_path is not None:
            alarm.snapshot_path = dto.snapshot_path


def upsert_clearance_alarm(session: Session, dto: ClearanceObservation) -> Alarm:
    """Create the open alarm of dto's fingerprint, or update it (last seen, min clearance)."""
    if dto.severity not in _SEVERITY_RANK:
        raise ValueError(f"unknown severity {dto.severity!r}")
    alarm = _open_alarm(session, dto.fingerprint)
    if alarm is not None:
        _apply(alarm, dto)
    else:
        x, y, z = dto.position_gcs
        alarm = Alarm(
            fingerprint=dto.fingerprint,
            kind="clearance",
            view=dto.view,
            severity=dto.severity,
            active=True,
            acknowledged=False,
            first_seen=dto.seen_at,
            last_seen=dto.seen_at,
            min_clearance_m=dto.clearance_m,
            count=1,
            clear_cycles=0,
            x_gcs=x,
            y_gcs=y,
            z_gcs=z,
            conductor=dto.conductor,
            height_m=dto.height_m,
            snapshot_path=dto.snapshot_path,
        )
        try:
            with session.begin_nested():
                session.add(alarm)
        except IntegrityError:
            # Another writer opened the same fingerprint first: update theirs.
            logger.info("alarm %s opened concurrently in view %s", dto.fingerprint, dto.view)
            existing = _open_alarm(session, dto.fingerprint)
            if existing is None:
                raise
            alarm = existing
            _apply(alarm, dto)
    if dto.measurement_id is not None:
        session.execute(
            update(Measurement)
            .where(Measurement.id == dto.measurement_id)
            .values(alarm_id=alarm.id)
        )
    session.flush()
    return alarm


def upsert_device_alarm(
    session: Session, view: str, code: str, severity: str, message: str, seen_at: datetime
) -> Alarm:
    """Open or refresh the device alarm ``code`` (e.g. camera_offline) of a view."""
    fingerprint = f"{view}:device:{code}"
    alarm = _open_alarm(session, fingerprint)
    if alarm is None:
        alarm = Alarm(
            fingerprint=fingerprint,
            kind="device",
            view=view,
            severity=severity,
            message=message,
            first_seen=seen_at,
            last_seen=seen_at,
            count=1,
            clear_cycles=0,
            active=True,
            acknowledged=False,
        )
        session.add(alarm)
    else:
        alarm.last_seen = max(alarm.last_seen, seen_at)
        alarm.count += 1
        alarm.message = message
        alarm.severity = severity
    session.flush()
    return alarm


def resolve_device_alarm(session: Session, view: str, code: str, at: datetime) -> Alarm | None:
    """Return the open device alarm ``code`` of a view to normal; None if none was open."""
    alarm = _open_alarm(session, f"{view}:device:{code}")
    if alarm is not None:
        alarm.active = False
        alarm.resolved_at = at
        session.flush()
    return alarm


def record_clear_cycle(
    session: Session,
    view: str,
    fingerprints_seen: Iterable[str],
    resolve_after_n: int,
    at: datetime | None = None,
) -> list[Alarm]:
    """Count a clear cycle for the view's open clearance alarms not seen; resolve after N.

    Returns the alarms that returned to normal in this call.
    """
    if resolve_after_n < 1:
        raise ValueError(f"resolve_after_n must be >= 1, got {resolve_after_n}")
    seen = set(fingerprints_seen)
    now = at or utcnow()
    stmt = select(Alarm).where(
        Alarm.view == view, Alarm.kind == "clearance", Alarm.active.is_(True)
    )
    resolved: list[Alarm] = []
    for alarm in session.scalars(stmt.with_for_update()):
        if alarm.fingerprint in seen:
            alarm.clear_cycles = 0
            continue
        alarm.clear_cycles += 1
        if alarm.clear_cycles >= resolve_after_n:
            alarm.active = False
            alarm.resolved_at = now
            resolved.append(alarm)
            logger.info("alarm %s in view %s returned to normal", alarm.id, view)
    session.flush()
    return resolved


def acknowledge(
    session: Session, alarm_id: int, who: str, comment: str, at: datetime | None = None
) -> Alarm:
    """Acknowledge an alarm, recording who, when and why; a second ack keeps the first."""
    alarm = session.get(Alarm, alarm_id, with_for_update=True)
    if alarm is None:
        raise AlarmNotFound(alarm_id)
    if not alarm.acknowledged:
        alarm.acknowledged = True
        alarm.acked_by = who
        alarm.acked_at = at or utcnow()
        alarm.ack_comment = comment
        session.add(
            Audit(
                who=who,
                action="alarm.ack",
                target=f"alarm:{alarm_id}",
                at=alarm.acked_at,
                details={"comment": comment},
            )
        )
        session.flush()
    return alarm


def get_alarm(session: Session, alarm_id: int) -> Alarm | None:
    """The alarm with its measurement history (oldest first) loaded, or None."""
    stmt = select(Alarm).where(Alarm.id == alarm_id).options(selectinload(Alarm.measurements))
    return session.scalars(stmt).one_or_none()


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def encode_cursor(last_seen: datetime, alarm_id: int, key: bytes) -> str:
    """An opaque, HMAC-signed cursor for the position (last_seen, id)."""
    payload = json.dumps([last_seen.isoformat(), alarm_id], separators=(",", ":")).encode()
    mac = hmac.new(key, payload, hashlib.sha256).digest()
    return f"{_b64(payload)}.{_b64(mac)}"


def decode_cursor(cursor: str, key: bytes) -> tuple[datetime, int]:
    """The position of a cursor; ValueError if it is malformed or was tampered with."""
    try:
        payload_b64, mac_b64 = cursor.split(".")
        payload, mac = _unb64(payload_b64), _unb64(mac_b64)
    except (ValueError, binascii.Error) as exc:
        raise ValueError("malformed cursor") from exc
    if not hmac.compare_digest(mac, hmac.new(key, payload, hashlib.sha256).digest()):
        raise ValueError("cursor signature mismatch")
    try:
        stamp, alarm_id = json.loads(payload)
        last_seen = datetime.fromisoformat(stamp)
    except (ValueError, TypeError) as exc:
        raise ValueError("malformed cursor payload") from exc
    if not isinstance(alarm_id, int) or last_seen.tzinfo is None:
        raise ValueError("malformed cursor payload")
    return last_seen, alarm_id


def list_alarms(
    session: Session, filters: AlarmFilters, limit: int, cursor: str | None, key: bytes
) -> AlarmPage:
    """One page of alarms, newest (last_seen, id) first, continuing after cursor."""
    if not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit must be in [1, {MAX_PAGE}], got {limit}")
    stmt = select(Alarm)
    conditions = []
    if filters.kind is not None:
        conditions.append(Alarm.kind == filters.kind)
    if filters.active is not None:
        conditions.append(Alarm.active.is_(filters.active))
    if filters.acknowledged is not None:
        conditions.append(Alarm.acknowledged.is_(filters.acknowledged))
    if filters.severity is not None:
        conditions.append(Alarm.severity == filters.severity)
    if filters.view is not None:
        conditions.append(Alarm.view == filters.view)
    if filters.since is not None:
        conditions.append(Alarm.last_seen >= filters.since)
    if filters.until is not None:
        conditions.append(Alarm.first_seen <= filters.until)
    if cursor is not None:
        after_seen, after_id = decode_cursor(cursor, key)
        conditions.append(
            or_(
                Alarm.last_seen < after_seen,
                and_(Alarm.last_seen == after_seen, Alarm.id < after_id),
            )
        )
    if conditions:
        stmt = stmt.where(*conditions)
    stmt = stmt.order_by(Alarm.last_seen.desc(), Alarm.id.desc()).limit(limit + 1)
    rows: Sequence[Alarm] = session.scalars(stmt).all()
    items = list(rows[:limit])
    next_cursor = None
    if len(rows) > limit:
        last = items[-1]
        next_cursor = encode_cursor(last.last_seen, last.id, key)
    return AlarmPage(items=items, next_cursor=next_cursor)


def open_clearance_positions(session: Session, view: str) -> dict[str, tuple[float, float]]:
    """Fingerprint -> (x_gcs, y_gcs) in metres of the view's active clearance alarms."""
    stmt = select(Alarm.fingerprint, Alarm.x_gcs, Alarm.y_gcs).where(
        Alarm.view == view,
        Alarm.kind == "clearance",
        Alarm.active.is_(True),
        Alarm.x_gcs.is_not(None),
        Alarm.y_gcs.is_not(None),
    )
    rows = session.execute(stmt).all()
    return {fp: (float(x), float(y)) for fp, x, y in rows if x is not None and y is not None}
