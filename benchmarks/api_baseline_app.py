"""Plain FastAPI apps the API benchmark serves beside towerwatch's (uvicorn factories).

- ``plain_app``: one route returning the same 50 alarm rows as ``GET /api/v1/alarms?limit=50``
  (newest last_seen first), read with the bare driver (sqlite3 or psycopg, one connection per
  worker thread), returned as a list of dicts so FastAPI encodes them through
  ``jsonable_encoder``. No authentication, no ORM, no response model.
- ``trivial_app``: one route returning a constant.

Configured by environment variables (uvicorn builds the app in its own process):
``TW_BENCH_PLAIN_BACKEND`` (``sqlite`` or ``postgresql``) and ``TW_BENCH_PLAIN_DSN`` (a file
path for SQLite, a libpq conninfo for PostgreSQL).
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
from datetime import UTC, datetime
from typing import Any

from fastapi import FastAPI

logger = logging.getLogger(__name__)

BACKEND_ENV = "TW_BENCH_PLAIN_BACKEND"
DSN_ENV = "TW_BENCH_PLAIN_DSN"

COLUMNS = (
    "id, fingerprint, kind, view, severity, message, active, acknowledged, first_seen, "
    "last_seen, resolved_at, count, min_clearance_m, height_m, x_gcs, y_gcs, z_gcs, "
    "conductor, acked_by, acked_at, ack_comment"
)
DATETIME_COLUMNS = ("first_seen", "last_seen", "resolved_at", "acked_at")
QUERY = f"SELECT {COLUMNS} FROM alarms ORDER BY last_seen DESC, id DESC LIMIT 50"


def _with_datetimes(row: dict[str, Any]) -> dict[str, Any]:
    for name in DATETIME_COLUMNS:
        value = row[name]
        if value is not None:
            row[name] = datetime.fromisoformat(value).replace(tzinfo=UTC)
    return row


def plain_app() -> FastAPI:
    """The bare-driver baseline: 50 rows as dicts, default (jsonable_encoder) encoding."""
    backend = os.environ.get(BACKEND_ENV, "")
    dsn = os.environ.get(DSN_ENV, "")
    if backend not in ("sqlite", "postgresql") or not dsn:
        raise RuntimeError(f"set {BACKEND_ENV} to sqlite or postgresql and {DSN_ENV}")
    local = threading.local()

    def rows() -> list[dict[str, Any]]:
        conn = getattr(local, "conn", None)
        if backend == "sqlite":
            if conn is None:
                conn = local.conn = sqlite3.connect(dsn, check_same_thread=False)
                conn.row_factory = sqlite3.Row
            # SQLite hands back text: parse the stamps as the ORM (and psycopg) would.
            return [_with_datetimes(dict(row)) for row in conn.execute(QUERY)]
        import psycopg
        from psycopg.rows import dict_row

        if conn is None:
            conn = local.conn = psycopg.connect(dsn, autocommit=True, row_factory=dict_row)
        with conn.cursor() as cur:
            cur.execute(QUERY)
            return list(cur.fetchall())

    app = FastAPI()

    @app.get("/plain/alarms")
    def plain_alarms() -> Any:
        """The newest 50 alarms (no response model: jsonable_encoder walks every field)."""
        return {"items": rows(), "next_cursor": None}

    @app.get("/healthz")
    def healthz() -> Any:
        """Readiness probe of the benchmark."""
        return {"status": "ok"}

    return app


def trivial_app() -> FastAPI:
    """The floor: a FastAPI route answering a constant."""
    app = FastAPI()

    @app.get("/trivial")
    def trivial() -> Any:
        """A constant."""
        return {"status": "ok"}

    @app.get("/healthz")
    def healthz() -> Any:
        """Readiness probe of the benchmark."""
        return {"status": "ok"}

    return app
