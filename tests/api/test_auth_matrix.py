"""The full auth matrix: every route x (no key, unknown key, revoked key, viewer, operator,
admin) -> 401 / 403 / its success code, and a refused request changes nothing.

A guard test fails when the app grows a route this matrix does not list.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from api_fakes import (
    CURSOR_KEY,
    FakeMonitor,
    auth,
    count_rows,
    database_copy,
    good_calibration_document,
    good_survey,
    migrate_template,
    seed_keys,
    seed_world,
)
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage.models import Audit, Calibration, Cycle

VIEW = "span12"
RANK = {"viewer": 0, "operator": 1, "admin": 2}


@dataclass(frozen=True)
class Route:
    """One route of the matrix: how to call it, who may, and what success answers."""

    method: str
    path: str  # as the app declares it, {names} filled from the seeded ids
    min_role: str
    success: int
    body: str | None = None  # name of a body in BODIES
    query: str = ""  # appended to the path (e.g. "?force=true")


BODIES: dict[str, Any] = {
    "ack": {"comment": "seen"},
    "flag": {"left": [800.0, 420.0]},
    "cycle": {"view": VIEW},
    "markers": {"points": [{"id": "P1.1", "pole": "P1", "xyz": [0.0, 90.0, 1.0]}]},
    "marks_a": {"marks": {"A": [[800.0, 90.0], [810.0, 80.0], [820.0, 70.0]]}},
}

ROUTES = [
    Route("GET", "/metrics", "viewer", 200),
    Route("GET", "/api/v1/alarms", "viewer", 200),
    Route("GET", "/api/v1/alarms/{alarm_id}", "viewer", 200),
    Route("GET", "/api/v1/alarms/{alarm_id}/snapshot", "viewer", 200),
    Route("POST", "/api/v1/alarms/{alarm_id}/ack", "operator", 200, "ack"),
    Route("GET", "/api/v1/status", "viewer", 200),
    Route("GET", "/api/v1/cycles", "viewer", 200),
    Route("GET", "/api/v1/cycles/{cycle_id}", "viewer", 200),
    Route("GET", "/api/v1/cycles/{cycle_id}/snapshot", "viewer", 200),
    Route("POST", "/api/v1/views/{view}/flags", "operator", 202, "flag"),
    Route("GET", "/api/v1/calibrations", "viewer", 200),
    Route("GET", "/api/v1/calibrations/{calibration_id}", "viewer", 200),
    Route("POST", "/api/v1/admin/calibrations", "admin", 201, "survey"),
    # 422: the fake daemon's striped frames hold no markers; the role check came first
    Route("POST", "/api/v1/admin/calibrations/proposals", "admin", 422, "markers"),
    # force: the seeded world has an active clearance alarm in the view
    Route(
        "POST",
        "/api/v1/admin/calibrations/{calibration_id}/activate",
        "admin",
        200,
        query="?force=true",
    ),
    Route("POST", "/api/v1/admin/cycles", "admin", 200, "cycle"),
    Route("POST", "/api/v1/admin/views/{view}/conductors/fit", "admin", 200, "marks_a"),
]
OPEN_ROUTES = {("GET", "/healthz")}


@pytest.fixture(scope="module")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return migrate_template(tmp_path_factory.mktemp("matrix"))


@pytest.fixture(scope="module")
def survey() -> dict[str, Any]:
    return good_survey(seed=5)


@pytest.fixture(scope="module")
def document() -> dict[str, Any]:
    return good_calibration_document(seed=6)


@dataclass
class World:
    """A seeded app: its client, database, daemon and the ids the paths need."""

    client: TestClient
    factory: sessionmaker[Session]
    monitor: FakeMonitor
    tokens: dict[str, str]
    ids: dict[str, Any]


@pytest.fixture
def world(template_db: Path, tmp_path: Path, document: dict[str, Any]) -> Iterator[World]:
    data_dir = tmp_path / "data"
    with database_copy(template_db, tmp_path) as factory:
        tokens = seed_keys(factory)
        ids = seed_world(factory, data_dir, VIEW, document)
        monitor = FakeMonitor(factory, views=(VIEW,))
        app = create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor, data_dir=data_dir)
        with TestClient(app) as client:
            yield World(client, factory, monitor, tokens, ids)


def _call(world: World, route: Route, headers: dict[str, str], survey: dict[str, Any]):
    path = route.path.format(**world.ids) + route.query
    body = (
        None if route.body is None else (survey if route.body == "survey" else BODIES[route.body])
    )
    if route.body == "markers":  # the nominal cameras: the demo calibration
        body = {**BODIES["markers"], "nominal": good_calibration_document(seed=6)}
    return world.client.request(route.method, path, json=body, headers=headers)


def _state(world: World) -> tuple[int, ...]:
    """What a refused request must not change."""
    return (
        count_rows(world.factory, Audit),
        count_rows(world.factory, Calibration),
        count_rows(world.factory, Cycle),
        sum(queue.pending for queue in world.monitor.queues.values()),
    )


ROUTE_IDS = [f"{r.method} {r.path}" for r in ROUTES]
BAD_CREDENTIALS = {
    "missing": {},
    "unknown": {"Authorization": "Bearer tw_not-a-real-key"},
    "basic": {"Authorization": "Basic dXNlcjpwYXNz"},
}


@pytest.mark.parametrize("route", ROUTES, ids=ROUTE_IDS)
@pytest.mark.parametrize("who", ["missing", "unknown", "basic", "revoked"])
def test_no_valid_key_is_401(world: World, survey, route: Route, who: str) -> None:
    headers = auth(world.tokens["revoked"]) if who == "revoked" else BAD_CREDENTIALS[who]
    before = _state(world)
    response = _call(world, route, headers, survey)
    assert response.status_code == 401, response.text
    assert response.headers["www-authenticate"] == "Bearer"
    assert _state(world) == before


@pytest.mark.parametrize("route", ROUTES, ids=ROUTE_IDS)
@pytest.mark.parametrize("role", list(RANK))
def test_role_matrix(world: World, survey, route: Route, role: str) -> None:
    allowed = RANK[role] >= RANK[route.min_role]
    before = _state(world)
    response = _call(world, route, auth(world.tokens[role]), survey)
    assert response.status_code == (route.success if allowed else 403), response.text
    if not allowed:
        assert _state(world) == before


BODY_ROUTES = [r for r in ROUTES if r.body is not None]


@pytest.mark.parametrize("route", BODY_ROUTES, ids=[f"{r.method} {r.path}" for r in BODY_ROUTES])
def test_malformed_json_without_a_key_is_401_not_422(world: World, route: Route) -> None:
    path = route.path.format(**world.ids)
    json_type = {"Content-Type": "application/json"}
    for headers in ({}, {"Authorization": "Bearer tw_nope"}, auth(world.tokens["revoked"])):
        response = world.client.post(path, content=b"{not json", headers={**headers, **json_type})
        assert response.status_code == 401, response.text
        assert response.headers["www-authenticate"] == "Bearer"
    headers = {**auth(world.tokens[route.min_role]), **json_type}
    assert world.client.post(path, content=b"{not json", headers=headers).status_code == 422


def test_healthz_is_the_only_open_route(world: World) -> None:
    assert world.client.get("/healthz").status_code == 200


def test_the_matrix_lists_every_route(world: World) -> None:
    paths = world.client.get("/openapi.json").json()["paths"]
    declared = {(method.upper(), path) for path, item in paths.items() for method in item}
    assert declared == {(r.method, r.path) for r in ROUTES} | OPEN_ROUTES
