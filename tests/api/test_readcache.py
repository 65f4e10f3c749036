"""The API's read cache: one query for many requests, and no stale answer after a write here."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage import migrate
from towerwatch.storage.apikeys import create_api_key, revoke_api_key
from towerwatch.storage.engine import make_engine, make_session_factory

KEY = b"readcache-test-cursor-key-0123"


@pytest.fixture
def factory(
    tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> Iterator[sessionmaker[Session]]:
    template = tmp_path_factory.mktemp("rc") / "t.db"
    migrate.upgrade(f"sqlite:///{template}")
    path = tmp_path / "rc.db"
    shutil.copy(template, path)
    engine = make_engine(f"sqlite:///{path}")
    yield make_session_factory(engine)
    engine.dispose()


def test_repeated_reads_hit_the_cache_and_a_revocation_here_is_seen_at_once(
    factory: sessionmaker[Session],
) -> None:
    with factory.begin() as s:
        token, key = create_api_key(s, "ops", "viewer")
        key_id = key.id
    app = create_app(factory, cursor_key=KEY)
    statements: list[str] = []
    engine = factory.kw["bind"]
    event.listen(engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    headers = {"Authorization": f"Bearer {token}"}
    with TestClient(app) as client:
        assert client.get("/api/v1/alarms", headers=headers).status_code == 200
        first = len(statements)
        for _ in range(5):
            assert client.get("/api/v1/alarms", headers=headers).status_code == 200
        assert len(statements) == first  # key and page served from the cache
        with factory.begin() as s:
            revoke_api_key(s, key_id)
        assert client.get("/api/v1/alarms", headers=headers).status_code == 401
