"""PostgreSQL for tests: the server's URL, a skip-or-fail guard, and a throwaway schema.

The server is 127.0.0.1:5432 (override with TOWERWATCH_TEST_PG_URL). Without one, tests skip
with the reason; with TOWERWATCH_REQUIRE_POSTGRES=1 (CI) they fail instead.
"""

from __future__ import annotations

import functools
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

PG_URL = os.environ.get(
    "TOWERWATCH_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


@functools.cache
def postgres_problem() -> str | None:
    """Why PostgreSQL cannot be used (probed once per test session), or None."""
    try:
        engine = create_engine(PG_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except (OperationalError, OSError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return f"PostgreSQL unreachable at {PG_URL}: {type(exc).__name__}: {first_line}"
    return None


def require_postgres() -> None:
    """Skip (or, under TOWERWATCH_REQUIRE_POSTGRES=1, fail) when PostgreSQL is unreachable."""
    reason = postgres_problem()
    if reason is not None:
        if os.environ.get("TOWERWATCH_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"TOWERWATCH_REQUIRE_POSTGRES=1 but {reason}", pytrace=False)
        pytest.skip(reason)


@contextmanager
def pg_schema() -> Iterator[str]:
    """A URL whose connections use a fresh, empty schema; dropped afterwards."""
    schema = f"tw_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_URL)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    try:
        url = make_url(PG_URL).update_query_dict({"options": f"-csearch_path={schema}"})
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


@contextmanager
def empty_database(backend: str, directory: Path) -> Iterator[str]:
    """The URL of a new, empty (unmigrated) database of the backend."""
    if backend == "sqlite":
        yield f"sqlite:///{directory / f'tw-{uuid.uuid4().hex[:8]}.db'}"
    else:
        require_postgres()
        with pg_schema() as url:
            yield url
