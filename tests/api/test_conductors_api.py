"""POST /api/v1/admin/views/{view}/conductors/fit: the daemon's conductor check, through the API.

The fake daemon answers as `Monitor.measure_conductors` does (tested against the simulated
pair in tests/monitoring/test_runtime.py); here: roles, the marks body, refusals and the audit.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from api_fakes import CURSOR_KEY, FakeMonitor, auth
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage.models import Audit

VIEW = "span12"
FIT = f"/api/v1/admin/views/{VIEW}/conductors/fit"


@pytest.fixture
def monitor(factory: sessionmaker[Session]) -> FakeMonitor:
    return FakeMonitor(factory, views=(VIEW,))


@pytest.fixture
def client(
    factory: sessionmaker[Session], monitor: FakeMonitor, tmp_path: Path
) -> Iterator[TestClient]:
    app = create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor, data_dir=tmp_path)
    with TestClient(app) as c:
        yield c


def _post(client: TestClient, token: str, body: Any = None, path: str = FIT) -> Any:
    return client.post(path, json=body, headers=auth(token))


def test_an_admin_gets_each_phase_measured_and_the_check_is_audited(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor, factory: sessionmaker[Session]
) -> None:
    r = _post(client, tokens["admin"])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["view"] == VIEW and body["conductors"][0]["sag_m"] == 11.42
    assert monitor.conductor_calls == [(VIEW, None)]
    marks = {"marks": {"A": [[800.0, 90.0], [810.5, 80.25], [820.0, 70.0]]}}
    assert _post(client, tokens["admin"], marks).status_code == 200
    assert monitor.conductor_calls[-1] == (
        VIEW,
        {"A": [(800.0, 90.0), (810.5, 80.25), (820.0, 70.0)]},
    )
    with factory() as s:
        rows = s.scalars(select(Audit).where(Audit.action == "conductors.fit")).all()
        assert len(rows) == 2 and rows[0].who == "admin-key" and rows[0].target == f"view:{VIEW}"
    for role in ("viewer", "operator"):
        assert _post(client, tokens[role]).status_code == 403


@pytest.mark.parametrize(
    ("marks", "message"),
    [
        ({"marks": {"A": "x"}}, "expected a list"),
        ({"marks": {"A": [[1.0, "v"]]}}, "marks A[0]"),
        ({"marks": {"A": [[1.0, 2.0]] * 201}}, "at most 200"),
        ({"marks": {"Z": [[1.0, 2.0]]}}, "no conductor Z"),
        ({"points": []}, "expected"),
    ],
)
def test_bad_marks_are_422_naming_the_problem(
    client: TestClient, tokens: dict[str, str], marks: Any, message: str
) -> None:
    r = _post(client, tokens["admin"], marks)
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"][0]["msg"]


def test_refusals_by_the_daemon_have_their_status(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    admin = tokens["admin"]
    assert (
        _post(client, admin, path="/api/v1/admin/views/elsewhere/conductors/fit").status_code == 404
    )
    monitor.busy.add(VIEW)
    assert _post(client, admin).status_code == 409
    monitor.busy.clear()
    monitor.conductor_error = "view span12 has no active calibration"
    r = _post(client, admin)
    assert r.status_code == 409 and "no active calibration" in r.json()["detail"]
    monitor.conductor_error = None
    monitor.capture_error = "the left camera moved during the capture"
    r = _post(client, admin)
    assert r.status_code == 503 and "moved" in r.json()["detail"]
