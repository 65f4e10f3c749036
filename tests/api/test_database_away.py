"""The API while the database is away (PostgreSQL behind a proxy that is cut): /status still
answers a key confirmed lately, with the spool's figures and database ok=false; routes that
need the database answer 503 with Retry-After, never 500 or 401; all recover when it returns."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from api_fakes import CURSOR_KEY, FakeMonitor, auth, seed_keys
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from net_support import TcpProxy
from pg_support import empty_database
from towerwatch.api import create_app
from towerwatch.storage import migrate
from towerwatch.storage.engine import make_engine, make_session_factory

SPOOL = {"queued": 3, "bytes": 4096, "oldest_age_s": 42.0, "dropped": 0, "rejected": 0}


@pytest.fixture
def world(tmp_path: Path) -> Iterator[tuple[TestClient, TcpProxy, dict[str, str]]]:
    with empty_database("postgresql", tmp_path) as url:
        migrate.upgrade(url)
        parsed = make_url(url)
        proxy = TcpProxy(parsed.host or "127.0.0.1", parsed.port or 5432)
        engine = make_engine(
            parsed.set(host="127.0.0.1", port=proxy.port), connect_args={"connect_timeout": 2}
        )
        try:
            factory = make_session_factory(engine)
            tokens = seed_keys(factory)
            monitor = FakeMonitor(factory)
            monitor.extra["store_and_forward"] = SPOOL
            app = create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor)
            with TestClient(app) as client:
                yield client, proxy, tokens
        finally:
            engine.dispose()
            proxy.close()


@pytest.mark.postgres
def test_status_answers_and_the_rest_is_503_while_the_database_is_away(world: Any) -> None:
    client, proxy, tokens = world
    viewer = auth(tokens["viewer"])
    up = client.get("/api/v1/status", headers=viewer)
    assert up.status_code == 200 and up.json()["database"]["ok"] is True
    assert up.json()["store_and_forward"] == SPOOL
    proxy.cut()
    time.sleep(1.1)  # past the 1 s read cache: the key must be looked up again
    away = client.get("/api/v1/status", headers=viewer)
    assert away.status_code == 200, away.text
    body = away.json()
    assert body["database"] == {"ok": False, "detail": "database unavailable"}
    assert body["store_and_forward"]["queued"] == 3 and body["cameras"]
    alarms = client.get("/api/v1/alarms", headers=viewer)
    assert alarms.status_code == 503 and alarms.headers["retry-after"] == "30"
    assert "database unavailable" in alarms.json()["detail"]
    # A key not confirmed lately cannot be checked: 503, not 401 (it may be valid).
    unseen = client.get("/api/v1/status", headers=auth(tokens["admin"]))
    assert unseen.status_code == 503
    metrics = client.get("/metrics", headers=viewer)
    assert metrics.status_code == 200
    assert "towerwatch_database_up 0.0" in metrics.text
    assert "towerwatch_spool_reports 3.0" in metrics.text
    assert "towerwatch_spool_oldest_age_seconds 42.0" in metrics.text
    proxy.restore()
    back = client.get("/api/v1/alarms", headers=viewer)
    assert back.status_code == 200, back.text
    assert client.get("/api/v1/status", headers=auth(tokens["admin"])).status_code == 200
