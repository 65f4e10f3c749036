"""REST API over a migrated SQLite file: auth matrix, alarm list/detail/ack, bad input.

Each test gets its own copy of a database migrated once per session, so requests commit
for real (as in production) without leaking between tests.
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, text
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.storage import migrate
from towerwatch.storage.alarms import (
    ClearanceObservation,
    acknowledge,
    encode_cursor,
    record_clear_cycle,
    resolve_device_alarm,
    upsert_clearance_alarm,
    upsert_device_alarm,
)
from towerwatch.storage.apikeys import (
    ApiKeyNotFound,
    authenticate,
    create_api_key,
    revoke_api_key,
    token_digest,
)
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.models import ApiKey, Audit, Cycle, Measurement

CURSOR_KEY = b"api-test-cursor-key-0123456789"
T0 = datetime(2025, 6, 1, 12, 0, tzinfo=UTC)
LIST = "/api/v1/alarms"


@pytest.fixture(scope="session")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database file migrated to head once; tests work on copies."""
    path = tmp_path_factory.mktemp("template") / "template.db"
    migrate.upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture
def factory(template_db: Path, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    path = tmp_path / "api.db"
    shutil.copy(template_db, path)
    engine = make_engine(f"sqlite:///{path}")
    yield make_session_factory(engine)
    engine.dispose()


@dataclass
class Seed:
    """Ids of the seeded alarms and the tokens of the seeded keys."""

    ids: dict[str, int]
    tokens: dict[str, str]


def _obs(view: str, fp: str, at: datetime, severity: str = "warning", clearance_m: float = 5.0):
    return ClearanceObservation(
        view=view,
        fingerprint=fp,
        severity=severity,
        clearance_m=clearance_m,
        height_m=20.0 - clearance_m,
        position_gcs=(1.0, 2.0, 20.0 - clearance_m),
        seen_at=at,
        conductor="A",
    )


def _measurement(session: Session, view: str, at: datetime, clearance_m: float) -> int:
    cycle = Cycle(view=view, started=at, state="done")
    session.add(cycle)
    session.flush()
    m = Measurement(
        cycle_id=cycle.id,
        measured_at=at,
        x_gcs=1.0,
        y_gcs=2.0,
        z_gcs=20.0 - clearance_m,
        height_m=20.0 - clearance_m,
        clearance_m=clearance_m,
        conductor="A",
        object_class="crane",
    )
    session.add(m)
    session.flush()
    return m.id


@pytest.fixture
def seed(factory: sessionmaker[Session]) -> Seed:
    """Alarms through the storage services, plus one key per role and one revoked key."""
    ids: dict[str, int] = {}
    tokens: dict[str, str] = {}
    with factory.begin() as s:
        # "crane": two sightings in v1 with measurements, the worse one second.
        for i, clearance in enumerate((6.0, 4.0)):
            at = T0 + timedelta(hours=i)
            mid = _measurement(s, "v1", at, clearance)
            dto = _obs("v1", "v1:clearance:0:1", at, clearance_m=clearance)
            dto = ClearanceObservation(**{**_fields(dto), "measurement_id": mid})
            ids["crane"] = upsert_clearance_alarm(s, dto).id
        # "tree": critical in v2, acknowledged.
        ids["tree"] = upsert_clearance_alarm(
            s, _obs("v2", "v2:clearance:5:5", T0 + timedelta(hours=2), "critical", 2.0)
        ).id
        acknowledge(s, ids["tree"], "alice", "crew dispatched", at=T0 + timedelta(hours=2))
        # "offline": device alarm in v1, resolved.
        ids["offline"] = upsert_device_alarm(
            s, "v1", "camera_offline", "notice", "left camera offline", T0 + timedelta(hours=3)
        ).id
        resolve_device_alarm(s, "v1", "camera_offline", T0 + timedelta(hours=4))
        # "shrub": resolved clearance alarm in v2 after two clear cycles.
        ids["shrub"] = upsert_clearance_alarm(
            s, _obs("v2", "v2:clearance:9:9", T0 + timedelta(hours=4), "notice", 8.0)
        ).id
        record_clear_cycle(
            s, "v2", ["v2:clearance:5:5"], resolve_after_n=1, at=T0 + timedelta(hours=5)
        )
        # Filler for pagination: eight warnings in v3, two of them at the same last_seen.
        for i in range(8):
            at = T0 + timedelta(hours=6 + min(i, 6))
            ids[f"fill{i}"] = upsert_clearance_alarm(s, _obs("v3", f"v3:clearance:{i}:0", at)).id
        for role in ("viewer", "operator", "admin"):
            tokens[role], _ = create_api_key(s, f"{role}-key", role)
        tokens["revoked"], revoked = create_api_key(s, "old-admin", "admin")
        revoke_api_key(s, revoked.id)
    return Seed(ids=ids, tokens=tokens)


def _fields(dto: ClearanceObservation) -> dict[str, object]:
    return {name: getattr(dto, name) for name in ClearanceObservation.__slots__}


@pytest.fixture
def client(factory: sessionmaker[Session]) -> Iterator[TestClient]:
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY)) as c:
        yield c


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _get(client: TestClient, seed: Seed, url: str, role: str = "viewer", **params: object):
    return client.get(url, params=params, headers=_auth(seed.tokens[role]))


def _all_ids(client: TestClient, seed: Seed, **params: object) -> list[int]:
    response = _get(client, seed, LIST, limit=500, **params)
    assert response.status_code == 200, response.text
    return [item["id"] for item in response.json()["items"]]


# -- open routes and docs -----------------------------------------------------------------


def test_healthz_is_open(client: TestClient) -> None:
    response = client.get("/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok"}


def test_openapi_documents_the_alarm_routes(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert {"/api/v1/alarms", "/api/v1/alarms/{alarm_id}", "/api/v1/alarms/{alarm_id}/ack"} <= set(
        spec["paths"]
    )
    assert "ApiKey" in spec["components"]["securitySchemes"]
    assert client.get("/docs").status_code == 200


def test_create_app_refuses_a_short_cursor_key(factory: sessionmaker[Session]) -> None:
    with pytest.raises(ValueError, match="cursor_key"):
        create_app(factory, cursor_key=b"short")


# -- auth matrix --------------------------------------------------------------------------

ROUTES = ["list", "detail", "ack"]
EXPECTED = {
    "viewer": {"list": 200, "detail": 200, "ack": 403},
    "operator": {"list": 200, "detail": 200, "ack": 200},
    "admin": {"list": 200, "detail": 200, "ack": 200},
}


def _call(client: TestClient, seed: Seed, route: str, headers: dict[str, str]):
    alarm = seed.ids["crane"]
    if route == "list":
        return client.get(LIST, headers=headers)
    if route == "detail":
        return client.get(f"{LIST}/{alarm}", headers=headers)
    return client.post(f"{LIST}/{alarm}/ack", json={"comment": "seen"}, headers=headers)


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Authorization": "Bearer tw_not-a-real-key"},
        {"Authorization": "Bearer "},
        {"Authorization": "Basic dXNlcjpwYXNz"},
        {"Authorization": "Bearer " + "x" * 5000},
    ],
    ids=["missing", "unknown", "empty", "basic", "huge"],
)
def test_missing_or_unknown_key_is_401(
    client: TestClient, seed: Seed, route: str, headers: dict[str, str]
) -> None:
    response = _call(client, seed, route, headers)
    assert response.status_code == 401, response.text
    assert response.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("route", ROUTES)
def test_revoked_key_is_401(client: TestClient, seed: Seed, route: str) -> None:
    response = _call(client, seed, route, _auth(seed.tokens["revoked"]))
    assert response.status_code == 401


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("role", sorted(EXPECTED))
def test_role_matrix(client: TestClient, seed: Seed, role: str, route: str) -> None:
    response = _call(client, seed, route, _auth(seed.tokens[role]))
    assert response.status_code == EXPECTED[role][route], response.text


def test_auth_comes_before_input_validation(client: TestClient) -> None:
    assert client.get(LIST, params={"limit": 0}).status_code == 401


# -- list ---------------------------------------------------------------------------------


def test_list_is_newest_first_with_contract_fields(client: TestClient, seed: Seed) -> None:
    response = _get(client, seed, LIST)
    assert response.status_code == 200
    body = response.json()
    assert body["next_cursor"] is None
    items = body["items"]
    assert len(items) == len(seed.ids)
    keys = [(item["last_seen"], item["id"]) for item in items]
    assert keys == sorted(keys, reverse=True)
    crane = next(item for item in items if item["id"] == seed.ids["crane"])
    assert {
        "id",
        "fingerprint",
        "kind",
        "view",
        "severity",
        "active",
        "acknowledged",
        "first_seen",
        "last_seen",
        "clearance_m",
        "height_m",
        "position_gcs",
        "conductor",
        "acked_by",
        "acked_at",
        "ack_comment",
        "count",
        "min_clearance_m",
    } <= set(crane)
    assert crane["first_seen"] == "2025-06-01T12:00:00Z"
    assert crane["last_seen"] == "2025-06-01T13:00:00Z"
    assert crane["clearance_m"] == crane["min_clearance_m"] == 4.0
    assert crane["position_gcs"] == [1.0, 2.0, 16.0]
    assert crane["count"] == 2


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        ({"kind": "device"}, {"offline"}),
        ({"state": "resolved"}, {"offline", "shrub"}),
        ({"state": "active", "view": "v1"}, {"crane"}),
        ({"acknowledged": "true"}, {"tree"}),
        ({"acknowledged": "false", "view": "v2"}, {"shrub"}),
        ({"severity": "critical"}, {"tree"}),
        ({"view": "v2"}, {"tree", "shrub"}),
        ({"kind": "clearance", "view": "v1"}, {"crane"}),
        # Window overlap: last_seen >= since and first_seen <= until.
        ({"since": "2025-06-01T15:30:00Z", "until": "2025-06-01T17:00:00Z"}, {"shrub"}),
        ({"until": "2025-06-01T12:30:00+00:00"}, {"crane"}),
        ({"since": "2025-06-01T23:30:00Z"}, {"fill6", "fill7"}),
    ],
)
def test_list_filters(
    client: TestClient, seed: Seed, params: dict[str, str], expected: set[str]
) -> None:
    got = _all_ids(client, seed, **params)
    assert sorted(got) == sorted(seed.ids[name] for name in expected)


def test_list_filter_state_is_the_active_flag(client: TestClient, seed: Seed) -> None:
    active = set(_all_ids(client, seed, state="active"))
    resolved = set(_all_ids(client, seed, state="resolved"))
    assert active.isdisjoint(resolved)
    assert active | resolved == set(seed.ids.values())


@pytest.mark.parametrize("params", [{}, {"view": "v3"}, {"state": "active"}])
def test_keyset_pagination_walks_every_alarm_once(
    client: TestClient, seed: Seed, params: dict[str, str]
) -> None:
    expected = _all_ids(client, seed, **params)
    seen: list[int] = []
    cursor = None
    pages = 0
    while True:
        query = {**params, "limit": 3, **({"cursor": cursor} if cursor else {})}
        body = _get(client, seed, LIST, **query).json()
        assert len(body["items"]) <= 3
        seen += [item["id"] for item in body["items"]]
        pages += 1
        cursor = body["next_cursor"]
        if cursor is None:
            break
        assert pages < 20
    assert seen == expected
    assert pages == -(-len(expected) // 3)


def test_pagination_survives_equal_last_seen(client: TestClient, seed: Seed) -> None:
    # fill6 and fill7 share last_seen: a page boundary between them must not drop either.
    first = _get(client, seed, LIST, limit=1).json()
    second = _get(client, seed, LIST, limit=1, cursor=first["next_cursor"]).json()
    ids = {first["items"][0]["id"], second["items"][0]["id"]}
    assert ids == {seed.ids["fill6"], seed.ids["fill7"]}


def _tamper(cursor: str) -> str:
    payload, mac = cursor.split(".")
    return f"{payload}.{'A' if mac[0] != 'A' else 'B'}{mac[1:]}"


@pytest.mark.parametrize(
    "make_cursor",
    [
        lambda good: _tamper(good),
        lambda good: good.split(".")[0],
        lambda _good: "not-a-cursor",
        lambda _good: "!!!.???",
        lambda _good: encode_cursor(T0, 1, b"some-other-key-entirely"),
    ],
    ids=["tampered-mac", "no-mac", "garbage", "bad-base64", "foreign-key"],
)
def test_invalid_cursor_is_422_naming_cursor(client: TestClient, seed: Seed, make_cursor) -> None:
    good = _get(client, seed, LIST, limit=2).json()["next_cursor"]
    assert good is not None
    response = _get(client, seed, LIST, limit=2, cursor=make_cursor(good))
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["query", "cursor"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("limit", 0),
        ("limit", 501),
        ("limit", "ten"),
        ("limit", 10**30),
        ("kind", "weather"),
        ("state", "open"),
        ("acknowledged", "perhaps"),
        ("severity", "fatal"),
        ("view", "v" * 65),
        ("since", "yesterday"),
        ("since", "2025-06-01T12:00:00"),  # naive: refused, not guessed
        ("until", "2025-13-45T99:00:00Z"),
        ("cursor", "c" * 600),
    ],
)
def test_bad_query_value_is_422_naming_the_field(
    client: TestClient, seed: Seed, field: str, value: object
) -> None:
    response = _get(client, seed, LIST, **{field: value})
    assert response.status_code == 422, response.text
    locs = [error["loc"] for error in response.json()["detail"]]
    assert ["query", field] in locs


def test_since_after_until_is_422(client: TestClient, seed: Seed) -> None:
    response = _get(client, seed, LIST, since="2025-06-02T00:00:00Z", until="2025-06-01T00:00:00Z")
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["query", "since"]


# -- detail -------------------------------------------------------------------------------


def test_detail_has_the_measurement_history(client: TestClient, seed: Seed) -> None:
    response = _get(client, seed, f"{LIST}/{seed.ids['crane']}")
    assert response.status_code == 200
    body = response.json()
    assert body["id"] == seed.ids["crane"]
    assert body["kind"] == "clearance"
    history = body["measurements"]
    assert [m["clearance_m"] for m in history] == [6.0, 4.0]
    assert [m["measured_at"] for m in history] == ["2025-06-01T12:00:00Z", "2025-06-01T13:00:00Z"]
    assert history[1]["position_gcs"] == [1.0, 2.0, 16.0]
    assert history[1]["object_class"] == "crane"


def test_device_alarm_detail_has_no_position(client: TestClient, seed: Seed) -> None:
    body = _get(client, seed, f"{LIST}/{seed.ids['offline']}").json()
    assert body["kind"] == "device"
    assert body["position_gcs"] is None
    assert body["active"] is False
    assert body["measurements"] == []


@pytest.mark.parametrize("alarm_id", [999_999, 2**31 - 1])
def test_unknown_id_is_404(client: TestClient, seed: Seed, alarm_id: int) -> None:
    assert _get(client, seed, f"{LIST}/{alarm_id}").status_code == 404
    response = client.post(
        f"{LIST}/{alarm_id}/ack", json={"comment": "x"}, headers=_auth(seed.tokens["operator"])
    )
    assert response.status_code == 404


@pytest.mark.parametrize("alarm_id", ["abc", "0", "-1", str(2**31), str(10**40), "1.5"])
def test_bad_id_is_422(client: TestClient, seed: Seed, alarm_id: str) -> None:
    response = _get(client, seed, f"{LIST}/{alarm_id}")
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["path", "alarm_id"]


# -- ack ----------------------------------------------------------------------------------


def test_ack_records_who_when_and_why(
    client: TestClient, seed: Seed, factory: sessionmaker[Session]
) -> None:
    alarm = seed.ids["crane"]
    headers = _auth(seed.tokens["operator"])
    response = client.post(f"{LIST}/{alarm}/ack", json={"comment": "crane moved"}, headers=headers)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["acknowledged"] is True
    assert body["active"] is True  # acknowledging does not resolve
    assert body["acked_by"] == "operator-key"
    assert body["ack_comment"] == "crane moved"
    assert body["acked_at"].endswith("Z")
    # Persisted (the request's transaction was committed) and audited.
    assert _get(client, seed, f"{LIST}/{alarm}").json()["acked_by"] == "operator-key"
    with factory() as s:
        audit = s.scalars(select(Audit).where(Audit.target == f"alarm:{alarm}")).one()
        assert (audit.who, audit.action) == ("operator-key", "alarm.ack")
    # A second ack (by someone else) keeps the first record.
    again = client.post(
        f"{LIST}/{alarm}/ack", json={"comment": "me too"}, headers=_auth(seed.tokens["admin"])
    )
    assert again.status_code == 200
    assert (again.json()["acked_by"], again.json()["ack_comment"]) == (
        "operator-key",
        "crane moved",
    )


def test_viewer_ack_changes_nothing(client: TestClient, seed: Seed) -> None:
    alarm = seed.ids["crane"]
    response = client.post(
        f"{LIST}/{alarm}/ack", json={"comment": "x"}, headers=_auth(seed.tokens["viewer"])
    )
    assert response.status_code == 403
    assert _get(client, seed, f"{LIST}/{alarm}").json()["acknowledged"] is False


@pytest.mark.parametrize(
    "body",
    [
        b"{not json",
        b'{"comment": "x"',
        b"",
        b"[]",
        b'"just a string"',
        b"{}",
        b'{"comment": ""}',
        b'{"comment": 42}',
        b'{"comment": null}',
        b'{"comment": "ok", "extra": 1}',
        b'{"comment": "' + b"y" * 2001 + b'"}',
        b'{"comment": 1e999999}',  # parsed as inf: the error answer must still encode
        b'{"comment": "' + b"\\u0000" * 5000 + b'"}',
    ],
)
def test_bad_ack_body_is_422_never_5xx(client: TestClient, seed: Seed, body: bytes) -> None:
    headers = {**_auth(seed.tokens["operator"]), "Content-Type": "application/json"}
    response = client.post(f"{LIST}/{seed.ids['crane']}/ack", content=body, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"]


@pytest.mark.parametrize("body", [b'{"comment": "\xff\xfe"}', b"[" * 5000 + b"]" * 5000])
def test_undecodable_ack_body_is_422_naming_the_body(
    client: TestClient, seed: Seed, body: bytes
) -> None:
    # Not UTF-8 / nested past the JSON parser's recursion limit: FastAPI's own answer is a 400;
    # ours is the 422 every other unusable body gets, and a 401 without a live key.
    headers = {**_auth(seed.tokens["operator"]), "Content-Type": "application/json"}
    response = client.post(f"{LIST}/{seed.ids['crane']}/ack", content=body, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body"]
    anonymous = client.post(
        f"{LIST}/{seed.ids['crane']}/ack",
        content=body,
        headers={"Content-Type": "application/json"},
    )
    assert anonymous.status_code == 401
    assert client.get(f"{LIST}/999999", headers=_auth(seed.tokens["viewer"])).status_code == 404


def test_oversized_body_is_413(client: TestClient, seed: Seed) -> None:
    headers = {**_auth(seed.tokens["operator"]), "Content-Type": "application/json"}
    big = b'{"comment": "' + b"z" * (70 * 1024) + b'"}'
    response = client.post(f"{LIST}/{seed.ids['crane']}/ack", content=big, headers=headers)
    assert response.status_code == 413


def test_oversized_streamed_body_is_413(client: TestClient, seed: Seed) -> None:
    headers = {**_auth(seed.tokens["operator"]), "Content-Type": "application/json"}

    def chunks() -> Iterator[bytes]:
        yield b'{"comment": "'
        for _ in range(20):
            yield b"z" * 8192
        yield b'"}'

    response = client.post(f"{LIST}/{seed.ids['crane']}/ack", content=chunks(), headers=headers)
    assert response.status_code == 413


def test_body_just_under_the_limit_is_validated_normally(client: TestClient, seed: Seed) -> None:
    headers = {**_auth(seed.tokens["operator"]), "Content-Type": "application/json"}
    body = b'{"comment": "' + b"z" * (60 * 1024) + b'"}'  # under 64 KiB, over the comment bound
    response = client.post(f"{LIST}/{seed.ids['crane']}/ack", content=body, headers=headers)
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "comment"]


# -- API keys -----------------------------------------------------------------------------


def test_token_is_stored_only_as_its_digest(factory: sessionmaker[Session]) -> None:
    with factory.begin() as s:
        token, key = create_api_key(s, "ops", "operator")
    assert token.startswith("tw_")
    assert len(token) >= 3 + 43  # 32 random bytes, base64url
    with factory() as s:
        rows = s.execute(text("SELECT * FROM api_keys")).mappings().all()
    assert len(rows) == 1
    row = rows[0]
    assert row["digest"] == hashlib.sha256(token.encode()).hexdigest() == token_digest(token)
    assert all(token not in str(value) for value in row.values())
    assert all(token[3:] not in str(value) for value in row.values())
    assert key.role == "operator"


def test_tokens_are_unique(factory: sessionmaker[Session]) -> None:
    with factory.begin() as s:
        tokens = {create_api_key(s, f"k{i}", "viewer")[0] for i in range(20)}
    assert len(tokens) == 20


def test_authenticate_updates_last_used_at_most_once_a_minute(
    factory: sessionmaker[Session],
) -> None:
    with factory.begin() as s:
        token, key = create_api_key(s, "poller", "viewer")
        assert key.last_used is None
        assert authenticate(s, token, now=T0) is key
        assert key.last_used == T0
        authenticate(s, token, now=T0 + timedelta(seconds=59))
        assert key.last_used == T0
        authenticate(s, token, now=T0 + timedelta(seconds=61))
        assert key.last_used == T0 + timedelta(seconds=61)
        assert authenticate(s, token + "x") is None
        assert authenticate(s, "") is None


def test_last_used_is_written_through_the_api(
    client: TestClient, seed: Seed, factory: sessionmaker[Session]
) -> None:
    assert _get(client, seed, LIST).status_code == 200
    with factory() as s:
        key = s.scalars(select(ApiKey).where(ApiKey.name == "viewer-key")).one()
        assert key.last_used is not None


def test_revoke(factory: sessionmaker[Session]) -> None:
    with factory.begin() as s:
        token, key = create_api_key(s, "temp", "admin")
        revoke_api_key(s, key.id)
        revoke_api_key(s, key.id)  # idempotent
        assert authenticate(s, token) is None
        with pytest.raises(ApiKeyNotFound):
            revoke_api_key(s, 999_999)
        with pytest.raises(ValueError, match="role"):
            create_api_key(s, "bad", "root")
