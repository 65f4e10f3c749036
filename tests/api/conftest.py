"""Database fixtures shared by the API tests: a migrated template copied per test, keys, a
data directory. test_alarms_api.py keeps its own (module fixtures win over these)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from api_fakes import database_copy, migrate_template, seed_keys
from sqlalchemy.orm import Session, sessionmaker


@pytest.fixture(scope="session")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database migrated to head once per session; tests work on copies."""
    return migrate_template(tmp_path_factory.mktemp("api-template"))


@pytest.fixture
def factory(template_db: Path, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    with database_copy(template_db, tmp_path) as f:
        yield f


@pytest.fixture
def tokens(factory: sessionmaker[Session]) -> dict[str, str]:
    """One key per role: {role: token}."""
    return seed_keys(factory)


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    path = tmp_path / "data"
    path.mkdir()
    return path
