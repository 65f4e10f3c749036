"""Flagging points for a view's next cycle, and the admin "run a cycle now"."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from api_fakes import (
    CURSOR_KEY,
    FakeMonitor,
    auth,
    count_rows,
)
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage.models import ApiKey, Audit, Cycle

VIEW = "span12"
FLAGS = f"/api/v1/views/{VIEW}/flags"
RUN = "/api/v1/admin/cycles"


@pytest.fixture
def monitor(factory: sessionmaker[Session]) -> FakeMonitor:
    return FakeMonitor(factory, views=(VIEW, "span13"), max_pending=2)


@pytest.fixture
def client(factory: sessionmaker[Session], monitor: FakeMonitor) -> Iterator[TestClient]:
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor)) as c:
        yield c


def _flag(client: TestClient, tokens: dict[str, str], body: Any, url: str = FLAGS):
    if isinstance(body, bytes):  # JSON the client would not encode (inf, NaN)
        headers = {**auth(tokens["operator"]), "Content-Type": "application/json"}
        return client.post(url, content=body, headers=headers)
    return client.post(url, json=body, headers=auth(tokens["operator"]))


# -- flags --------------------------------------------------------------------------------


def test_flag_a_point(client: TestClient, tokens: dict[str, str], monitor: FakeMonitor) -> None:
    response = _flag(client, tokens, {"left": [812.5, 433.0], "object_class": "crane"})
    assert response.status_code == 202, response.text
    assert response.json() == {"view": VIEW, "pending": 1}
    (candidate,) = monitor.taken(VIEW)
    assert candidate.uv_left == (812.5, 433.0)
    assert candidate.box_left is None and candidate.uv_right is None
    assert candidate.object_class == "crane"
    assert candidate.source == "operator:operator-key"


def test_flag_a_box_from_an_external_detector(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    body = {
        "box": [100, 200, 180, 320],
        "right": [60.0, 201.0],
        "source": "ml:yolo-v8",
        "score": 0.87,
        "object_class": "tree",
    }
    assert _flag(client, tokens, body).status_code == 202
    (candidate,) = monitor.taken(VIEW)
    assert candidate.box_left == (100.0, 200.0, 180.0, 320.0)
    assert candidate.top_uv_left == (140.0, 200.0)
    assert candidate.uv_right == (60.0, 201.0)
    assert (candidate.source, candidate.score, candidate.object_class) == (
        "ml:yolo-v8",
        0.87,
        "tree",
    )


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({}, None),
        ({"left": [1, 2], "box": [0, 0, 5, 5]}, None),
        ({"box": [10, 0, 5, 5]}, "box"),
        ({"box": [0, 9, 5, 5]}, "box"),
        ({"left": [1]}, "left"),
        ({"left": [1, 2, 3]}, "left"),
        ({"left": ["a", 2]}, "left"),
        (b'{"left": [1e999999, 2]}', "left"),  # parsed as inf
        ({"left": [1e12, 2]}, "left"),
        ({"left": [1, 2], "right": [1]}, "right"),
        ({"left": [1, 2], "object_class": "ufo"}, "object_class"),
        ({"left": [1, 2], "source": "has spaces"}, "source"),
        ({"left": [1, 2], "source": "x" * 65}, "source"),
        ({"left": [1, 2], "source": ""}, "source"),
        (b'{"left": [1, 2], "score": -1e999999}', "score"),
        (b'{"left": [NaN, 2]}', "left"),
        ({"left": [1, 2], "colour": "red"}, "colour"),
        ([], None),
        ("point", None),
    ],
)
def test_bad_flag_is_422_naming_the_field(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor, body: Any, field: str | None
) -> None:
    response = _flag(client, tokens, body)
    assert response.status_code == 422, response.text
    locs = [error["loc"] for error in response.json()["detail"]]
    if field is None:
        assert all(loc[0] == "body" for loc in locs)
    else:
        assert any(loc[:2] == ["body", field] for loc in locs), locs
    assert monitor.taken(VIEW) == []


def test_unknown_view_is_404_and_bad_name_422(client: TestClient, tokens: dict[str, str]) -> None:
    assert _flag(client, tokens, {"left": [1, 2]}, "/api/v1/views/span99/flags").status_code == 404
    response = _flag(client, tokens, {"left": [1, 2]}, "/api/v1/views/-bad-/flags")
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["path", "view"]


def test_full_queue_is_429(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    assert [_flag(client, tokens, {"left": [i, i]}).status_code for i in range(3)] == [
        202,
        202,
        429,
    ]
    assert len(monitor.taken(VIEW)) == 2
    # The other view's queue is its own.
    assert _flag(client, tokens, {"left": [1, 1]}, "/api/v1/views/span13/flags").status_code == 202


def test_flags_need_a_daemon(factory: sessionmaker[Session], tokens: dict[str, str]) -> None:
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY)) as c:
        assert _flag(c, tokens, {"left": [1, 2]}).status_code == 503
        # Authentication still comes first.
        assert c.post(FLAGS, json={"left": [1, 2]}).status_code == 401


def test_failing_daemon_is_503(
    client: TestClient, tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    monitor.daemon_error = "daemon stopping"
    response = _flag(client, tokens, {"left": [1, 2]})
    assert response.status_code == 503
    assert response.json()["detail"] == "daemon stopping"


# -- run a cycle now ----------------------------------------------------------------------


def _run(client: TestClient, tokens: dict[str, str], body: Any):
    return client.post(RUN, json=body, headers=auth(tokens["admin"]))


def test_run_cycle_now(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], monitor: FakeMonitor
) -> None:
    with factory() as s:  # first use of the key: authenticating writes last_used
        assert s.scalars(select(ApiKey).where(ApiKey.name == "admin-key")).one().last_used is None
    # The fake writes its cycle from its own session: had the request kept the key's
    # last_used write open, SQLite would refuse that write ("database is locked").
    response = _run(client, tokens, {"view": VIEW})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["id"] == monitor.cycles_run[-1]
    assert (body["view"], body["trigger"], body["state"]) == (VIEW, "api", "done")
    assert body["outcome"] == "clear"
    assert [m["source"] for m in body["measurements"]] == ["flagged"]
    with factory() as s:
        audit = s.scalars(select(Audit).where(Audit.action == "cycle.run")).one()
        assert (audit.who, audit.target) == ("admin-key", f"cycle:{body['id']}")
        assert audit.details == {"view": VIEW, "outcome": "clear"}


@pytest.mark.parametrize(
    ("setup", "body", "code"),
    [
        ("none", {"view": "span99"}, 404),
        ("busy", {"view": VIEW}, 409),
        ("daemon", {"view": VIEW}, 503),
        ("none", {}, 422),
        ("none", {"view": VIEW, "extra": 1}, 422),
        ("none", {"view": "../x"}, 422),
        ("none", {"view": 12}, 422),
    ],
)
def test_run_cycle_failures(
    client: TestClient,
    tokens: dict[str, str],
    factory: sessionmaker[Session],
    monitor: FakeMonitor,
    setup: str,
    body: Any,
    code: int,
) -> None:
    if setup == "busy":
        monitor.busy.add(VIEW)
    elif setup == "daemon":
        monitor.daemon_error = "daemon stopping"
    response = _run(client, tokens, body)
    assert response.status_code == code, response.text
    if setup == "busy":  # a scheduled cycle holds the view: come back in a few seconds
        assert response.headers["Retry-After"] == "5"
    assert count_rows(factory, Cycle) == 0
    with factory() as s:
        assert s.scalars(select(Audit).where(Audit.action == "cycle.run")).all() == []


def test_run_cycle_needs_a_daemon(factory: sessionmaker[Session], tokens: dict[str, str]) -> None:
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY)) as c:
        assert _run(c, tokens, {"view": VIEW}).status_code == 503
