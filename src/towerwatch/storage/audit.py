"""Audit rows: who did what to which target, when, with JSON details.

Like every storage service this flushes but never commits; the audit row shares the
transaction of the change it records, so one is never written without the other.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from towerwatch.storage.models import Audit, utcnow

logger = logging.getLogger(__name__)

MAX_WHO = 128
MAX_ACTION = 64
MAX_TARGET = 256


def check_json(value: Any, what: str) -> None:
    """Raise ValueError unless value is strict JSON (no NaN/inf, str keys, plain types)."""
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not storable as JSON: {exc}") from exc


def check_aware(value: datetime, what: str) -> None:
    """Raise ValueError unless value is a timezone-aware datetime."""
    if not isinstance(value, datetime):
        raise ValueError(f"{what} must be a datetime, got {type(value).__name__}")
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError(f"{what} is a naive datetime ({value!r}): pass an aware UTC datetime")


def check_who(who: str) -> None:
    """Raise ValueError unless who can be recorded as an audit actor."""
    if not isinstance(who, str) or not who or len(who) > MAX_WHO:
        raise ValueError(f"audit 'who' must have 1 to {MAX_WHO} characters, got {who!r}")


def record_audit(
    session: Session,
    who: str,
    action: str,
    target: str | None,
    details: dict[str, Any] | None = None,
    at: datetime | None = None,
) -> Audit:
    """Add an audit row (e.g. action "calibration.activate", target "calibration:12")."""
    check_who(who)
    if not action or len(action) > MAX_ACTION:
        raise ValueError(f"audit action must have 1 to {MAX_ACTION} characters, got {action!r}")
    if target is not None and len(target) > MAX_TARGET:
        raise ValueError(f"audit target longer than {MAX_TARGET} characters")
    if details is not None:
        check_json(details, f"audit details of {action}")
    if at is not None:
        check_aware(at, "audit time")
    row = Audit(who=who, action=action, target=target, at=at or utcnow(), details=details)
    session.add(row)
    session.flush()
    logger.info("audit: %s %s %s", who, action, target or "-")
    return row


def list_audit(
    session: Session, action: str | None = None, target: str | None = None, limit: int = 100
) -> Sequence[Audit]:
    """Audit rows, newest first, optionally of one action and/or target."""
    if not 1 <= limit <= 500:
        raise ValueError(f"limit must be in [1, 500], got {limit}")
    stmt = select(Audit)
    if action is not None:
        stmt = stmt.where(Audit.action == action)
    if target is not None:
        stmt = stmt.where(Audit.target == target)
    return session.scalars(stmt.order_by(Audit.at.desc(), Audit.id.desc()).limit(limit)).all()
