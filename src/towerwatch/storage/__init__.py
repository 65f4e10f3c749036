"""Storage: SQLAlchemy models, engine/session factories, migrations and service functions.

Nothing is built at import time: callers make an engine with :func:`make_engine`.
Service functions live in their modules (alarms, apikeys, audit, calibrations, cycles,
retention); they flush but never commit, the caller owns the transaction.
"""

from towerwatch.storage.engine import make_engine, make_session_factory, normalize_url
from towerwatch.storage.models import (
    Alarm,
    ApiKey,
    Audit,
    Base,
    Calibration,
    Cycle,
    Measurement,
)

__all__ = [
    "Alarm",
    "ApiKey",
    "Audit",
    "Base",
    "Calibration",
    "Cycle",
    "Measurement",
    "make_engine",
    "make_session_factory",
    "normalize_url",
]
