"""Fixtures most API test modules share: a migrated database copied per test, seeded keys.

A module that needs other ones (more views, a PostgreSQL database) defines its own, which
take precedence over these.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from api_fakes import database_copy, migrate_template, seed_keys
from sqlalchemy.orm import Session, sessionmaker


@pytest.fixture(scope="module")
def template_db(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated SQLite database, once per module (copied for each test by `factory`)."""
    return migrate_template(tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]))


@pytest.fixture
def factory(template_db: Path, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    """Sessions on this test's own copy of the template database."""
    with database_copy(template_db, tmp_path) as f:
        yield f


@pytest.fixture
def tokens(factory: sessionmaker[Session]) -> dict[str, str]:
    """Bearer tokens by role (viewer, operator, admin, ...) seeded in the test's database."""
    return seed_keys(factory)
