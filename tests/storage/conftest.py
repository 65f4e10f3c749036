"""Shared database fixtures of the storage tests: SQLite and PostgreSQL, rollback per test.

PostgreSQL tests use a fresh schema on 127.0.0.1:5432 (override with TOWERWATCH_TEST_PG_URL).
They skip with a reason when the server is unreachable, and fail instead when
TOWERWATCH_REQUIRE_POSTGRES=1 (CI). test_storage.py keeps its own copies of these fixtures
(same names); module fixtures win over conftest ones, so both coexist.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from pg_support import empty_database
from towerwatch.storage import migrate
from towerwatch.storage.engine import make_engine

BACKENDS = ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]


@pytest.fixture(scope="session", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def fresh_database(backend: str, tmp_path: Path) -> Callable[[], AbstractContextManager[str]]:
    """A factory of empty databases of the test's backend (for migration tests)."""
    return lambda: empty_database(backend, tmp_path)


@pytest.fixture(scope="session")
def migrated_url(backend: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A database migrated to head once per test session and backend."""
    with empty_database(backend, tmp_path_factory.mktemp("db")) as url:
        migrate.upgrade(url)
        yield url


@pytest.fixture(scope="session")
def engine(migrated_url: str) -> Iterator[Engine]:
    eng = make_engine(migrated_url)
    yield eng
    eng.dispose()


@pytest.fixture
def session(engine: Engine) -> Iterator[Session]:
    """A session inside an outer transaction rolled back after the test."""
    connection = engine.connect()
    outer = connection.begin()
    db = Session(bind=connection, join_transaction_mode="create_savepoint")
    try:
        yield db
    finally:
        db.close()
        outer.rollback()
        connection.close()
