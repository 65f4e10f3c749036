"""The API's read cache: one query for many requests, and no stale answer after a write here."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from api_fakes import T0, FakeMonitor, add_cycle, auth, seed_keys
from fastapi.testclient import TestClient
from sqlalchemy import event, select, update
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage import migrate
from towerwatch.storage.alarms import ClearanceObservation, upsert_clearance_alarm
from towerwatch.storage.apikeys import create_api_key, revoke_api_key
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.models import Alarm, ApiKey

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


# -- the read routes ------------------------------------------------------------------------

READS = (
    "/api/v1/status",
    "/api/v1/cycles?limit=20",
    "/api/v1/calibrations",
    "/metrics",
    "/api/v1/alarms?limit=50",
)


def _statements(factory: sessionmaker[Session]) -> list[str]:
    statements: list[str] = []
    event.listen(factory.kw["bind"], "before_cursor_execute", lambda *a: statements.append(a[2]))
    return statements


def _alarm(factory: sessionmaker[Session], fingerprint: str) -> int:
    observation = ClearanceObservation(
        view="span12",
        fingerprint=fingerprint,
        severity="critical",
        clearance_m=4.0,
        height_m=16.0,
        position_gcs=(1.0, 60.0, 16.0),
        seen_at=T0,
        conductor="A",
    )
    with factory.begin() as s:
        return upsert_clearance_alarm(s, observation).id


def test_read_routes_ask_the_database_once_and_see_a_cycle_written_here_at_once(
    factory: sessionmaker[Session],
) -> None:
    tokens = seed_keys(factory)
    first_cycle = add_cycle(factory, "span12", T0)
    alarm_id = _alarm(factory, "span12:clearance:0:30")
    paths = (*READS, f"/api/v1/alarms/{alarm_id}")
    app = create_app(factory, cursor_key=KEY, monitor=FakeMonitor(factory))
    app.state.read_cache.ttl_s = 3600.0  # no expiry within the test, however slow the machine
    statements = _statements(factory)
    with TestClient(app, headers=auth(tokens["viewer"])) as client:
        for path in paths:
            assert client.get(path).status_code == 200, path
        asked = len(statements)
        answers = {path: client.get(path).content for path in paths}
        for path in paths:
            again = client.get(path).content
            assert path == "/metrics" or again == answers[path], path  # CPU seconds move
        assert len(statements) == asked  # every answer came from the read cache
        assert client.get("/api/v1/cycles?limit=20").json()["items"][0]["id"] == first_cycle

        second_cycle = add_cycle(factory, "span12", T0 + timedelta(minutes=5))
        status = client.get("/api/v1/status").json()
        assert status["views"][0]["last_cycle"]["id"] == second_cycle
        assert client.get("/api/v1/cycles?limit=20").json()["items"][0]["id"] == second_cycle
        assert 'towerwatch_cycles_total{outcome="clear",view="span12"} 2.0' in (
            client.get("/metrics").text
        )


def test_a_bulk_update_here_drops_the_cached_answers(factory: sessionmaker[Session]) -> None:
    tokens = seed_keys(factory)
    alarm_id = _alarm(factory, "span12:clearance:0:30")
    app = create_app(factory, cursor_key=KEY)
    app.state.read_cache.ttl_s = 3600.0
    with TestClient(app, headers=auth(tokens["viewer"])) as client:
        assert client.get(f"/api/v1/alarms/{alarm_id}").json()["severity"] == "critical"
        with factory.begin() as s:  # an ORM-enabled UPDATE: no object is flushed
            s.execute(update(Alarm).where(Alarm.id == alarm_id).values(severity="warning"))
        assert client.get(f"/api/v1/alarms/{alarm_id}").json()["severity"] == "warning"


def test_status_reads_the_daemon_on_every_request(factory: sessionmaker[Session]) -> None:
    tokens = seed_keys(factory)
    monitor = FakeMonitor(factory)
    app = create_app(factory, cursor_key=KEY, monitor=monitor)
    app.state.read_cache.ttl_s = 3600.0
    with TestClient(app, headers=auth(tokens["viewer"])) as client:
        assert client.get("/api/v1/status").json()["views"][0]["running"] is False
        monitor.busy.add("span12")  # no database write: only the daemon knows
        assert client.get("/api/v1/status").json()["views"][0]["running"] is True


def test_last_used_is_recorded_but_not_written_on_every_request(
    factory: sessionmaker[Session],
) -> None:
    tokens = seed_keys(factory)
    app = create_app(factory, cursor_key=KEY)
    statements = _statements(factory)
    with TestClient(app, headers=auth(tokens["viewer"])) as client:
        for k in range(5):
            # A write here drops the cached key, so each request looks the key up again.
            add_cycle(factory, "span12", T0 + timedelta(minutes=k))
            assert client.get("/api/v1/status").status_code == 200
    lookups = [s for s in statements if s.lstrip().startswith("SELECT") and "api_keys" in s]
    writes = [s for s in statements if s.lstrip().startswith("UPDATE api_keys")]
    assert len(lookups) == 5
    assert len(writes) == 1
    with factory() as s:
        key = s.scalars(select(ApiKey).where(ApiKey.name == "viewer-key")).one()
        assert key.last_used is not None
