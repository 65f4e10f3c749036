"""Failed authentication is rate-limited per client address (token bucket), over the API."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from api_fakes import CURSOR_KEY, auth, database_copy, migrate_template, seed_keys
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.api.ratelimit import AuthFailureLimit, AuthFailureLimiter

ALARMS = "/api/v1/alarms"
BURST = 5


@pytest.fixture(scope="module")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return migrate_template(tmp_path_factory.mktemp("ratelimit"))


@pytest.fixture
def factory(template_db: Path, tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    with database_copy(template_db, tmp_path) as f:
        yield f


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def app(factory: sessionmaker[Session], clock: Clock):  # type: ignore[no-untyped-def]
    app = create_app(factory, cursor_key=CURSOR_KEY)
    # 5 failures at once, then one more every 2 s, on an injected clock
    app.state.auth_limiter = AuthFailureLimiter(AuthFailureLimit(BURST, 30.0), clock=clock)
    return app


def test_bad_keys_get_401_then_429_with_retry_after(app, factory, clock: Clock) -> None:  # type: ignore[no-untyped-def]
    tokens = seed_keys(factory)
    with TestClient(app, client=("198.51.100.7", 4000)) as attacker:
        codes = [attacker.get(ALARMS, headers=auth(f"guess-{k}")).status_code for k in range(8)]
        assert codes == [401] * BURST + [429] * 3
        blocked = attacker.get(ALARMS, headers=auth("guess-x"))
        assert blocked.status_code == 429
        assert blocked.headers["retry-after"] == "2"
        assert "too many failed authentications" in blocked.json()["detail"]
        # Blocked before the key is looked up: a good key from that address waits too.
        assert attacker.get(ALARMS, headers=auth(tokens["viewer"])).status_code == 429
        # A missing key counts as a failure as well; /healthz stays open.
        assert attacker.get("/healthz").status_code == 200
        clock.now += 2.0  # one token back
        assert attacker.get(ALARMS, headers=auth(tokens["viewer"])).status_code == 200
        assert attacker.get(ALARMS).status_code == 401  # spends the token again
        assert attacker.get(ALARMS, headers=auth(tokens["viewer"])).status_code == 429
    with TestClient(app, client=("203.0.113.9", 4000)) as operator:
        assert operator.get(ALARMS, headers=auth(tokens["viewer"])).status_code == 200


def test_good_keys_never_spend_the_budget(app, factory) -> None:  # type: ignore[no-untyped-def]
    tokens = seed_keys(factory)
    with TestClient(app, client=("198.51.100.8", 4000)) as poller:
        for _ in range(3 * BURST):
            assert poller.get(ALARMS, headers=auth(tokens["viewer"])).status_code == 200
        # Forbidden (403) is a known key with too low a role: not an authentication failure.
        for _ in range(3 * BURST):
            r = poller.post(
                "/api/v1/admin/cycles", json={"view": "x"}, headers=auth(tokens["viewer"])
            )
            assert r.status_code == 403
        assert poller.get(ALARMS, headers=auth("nope")).status_code == 401


def test_malformed_json_with_a_bad_key_counts(app, factory) -> None:  # type: ignore[no-untyped-def]
    seed_keys(factory)
    with TestClient(app, client=("198.51.100.9", 4000)) as c:
        codes = [
            c.post(
                "/api/v1/alarms/1/ack",
                content=b"{not json",
                headers={**auth("nope"), "content-type": "application/json"},
            ).status_code
            for _ in range(BURST + 1)
        ]
        assert codes == [401] * BURST + [429]


def test_the_limiter_forgets_the_quietest_address_first() -> None:
    lim = AuthFailureLimiter(AuthFailureLimit(1, 1.0), clock=lambda: 0.0, max_addresses=2)
    for address in ("a", "b", "c"):
        lim.failed(address)
    assert lim.retry_after_s("a") is None  # forgotten: bounded memory under a spoofed flood
    assert lim.retry_after_s("b") == pytest.approx(60.0)
    assert lim.retry_after_s("c") == pytest.approx(60.0)


@pytest.mark.parametrize(("burst", "per_minute"), [(0, 1.0), (1, 0.0), (1, float("nan"))])
def test_limits_are_checked(burst: int, per_minute: float) -> None:
    with pytest.raises(ValueError, match="burst|per_minute"):
        AuthFailureLimit(burst, per_minute)
